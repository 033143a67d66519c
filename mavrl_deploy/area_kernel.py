"""The area resampling of depth.py as one compiled loop (numba, GIL released): ~0.6 ms a D435i frame vs ~3 ms in numpy.

depth.preprocess_depth maps every flight frame onto the network view in the depth worker thread. In numpy
that is a table lookup, cv2.integral and a dozen whole-array operations, each a round trip through memory
and most of them holding the GIL: the flight loop's thread then waits for it (2-4 ms stalls in
the ticks that overlapped a frame). This kernel does the same arithmetic in the same order, so its output
is bit-identical to the numpy path it replaced (tests/test_depth.py holds that path as the reference), and
`nogil=True` lets the loop run while it works. Compiled once per machine (numba's on-disk cache) on first use
(depth.warm_up does that at start-up, not on a flight's first frame). The cache goes beside this file, else
under NUMBA_CACHE_DIR or the user's cache directory; where none is writable (a read-only install run by a
hardened systemd unit that sets none: systemd/mavrl-flight.service sets one) it is compiled at each start.
"""

from __future__ import annotations

import numba
import numpy as np


def _area_resample(d_mm, lut, iy, fy, ix, fx, scale, offset, integral, corners, out):  # pragma: no cover (compiled)
    """out[a, b] = clip(rint(box_sum(lut[d_mm]) over network pixel (a, b) * scale[a, b] + offset[a, b]), 0, 255).

    d_mm (H, W) uint16; lut (65536,) float32; iy, fy: the n + 1 row edges (integer part, fraction (n + 1, 1));
    ix, fx: the column edges; scale, offset (n, n) float64 (depth._Plan); integral (H + 1, W + 1) and corners
    (n + 1, n + 1) float64 scratch; out (n, n) uint8.
    """
    h, w = d_mm.shape
    n = out.shape[0]
    # Integral image as cv2.integral computes it: S[i + 1, j + 1] = S[i, j + 1] + (running sum of row i to j).
    for j in range(w + 1):
        integral[0, j] = 0.0
    for i in range(h):
        integral[i + 1, 0] = 0.0
        s = 0.0
        for j in range(w):
            s += lut[d_mm[i, j]]
            integral[i + 1, j + 1] = integral[i, j + 1] + s
    # The integral at each pixel-edge corner: bilinear inside a pixel (exact for a piecewise-constant image),
    # rows first, then columns, as the numpy path did it.
    for a in range(n + 1):
        r0, r1, wy = iy[a], min(iy[a] + 1, h), fy[a, 0]
        for b in range(n + 1):
            c0, c1 = ix[b], min(ix[b] + 1, w)
            left = integral[r0, c0] + (integral[r1, c0] - integral[r0, c0]) * wy
            right = integral[r0, c1] + (integral[r1, c1] - integral[r0, c1]) * wy
            corners[a, b] = left + (right - left) * fx[b]
    for a in range(n):
        for b in range(n):
            box = corners[a + 1, b + 1] - corners[a, b + 1]
            box -= corners[a + 1, b]
            box += corners[a, b]
            v = np.rint(box * scale[a, b] + offset[a, b])
            out[a, b] = np.uint8(min(max(v, 0.0), 255.0))


def compile_kernel(fn):
    """numba.njit(nogil) with the on-disk cache where there is somewhere to keep it, without it elsewhere."""
    try:
        return numba.njit(nogil=True, cache=True)(fn)
    except RuntimeError:        # numba: "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(fn)


area_resample = compile_kernel(_area_resample)
