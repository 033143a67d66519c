"""Counter-based random numbers for the noise models: the same draws whatever the thread count."""

from __future__ import annotations

import numpy as np
from numba import njit

GOLDEN = np.uint64(0x9E3779B97F4A7C15)
STREAM_FLY = np.uint64(1 << 40)   # counter offset of the flying-pixel draws (normal draws use 0..H*W-1)


@njit(cache=True, error_model="numpy")
def mix64(x):
    # splitmix64's finaliser (Steele, Lea, Flood 2014): a bijective 64-bit hash.
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@njit(cache=True, error_model="numpy")
def frame_key(seed, step, index):
    k = mix64(np.uint64(seed) * GOLDEN + np.uint64(step))
    return mix64(k ^ (np.uint64(index) * np.uint64(0xD1B54A32D192ED03) + GOLDEN))


@njit(cache=True, error_model="numpy")
def normal_draw(key, counter):
    # Irwin-Hall of four 16-bit lanes of one hash: mean 0, variance 1, tails cut at +-3.46 sigma.
    hsh = mix64(key + np.uint64(counter) * GOLDEN)
    m = np.uint64(0xFFFF)
    s = float(hsh & m) + float((hsh >> np.uint64(16)) & m) + float((hsh >> np.uint64(32)) & m) + float(hsh >> np.uint64(48))
    return ((s + 2.0) / 65536.0 - 2.0) * 1.7320508075688772
