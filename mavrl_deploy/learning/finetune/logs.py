"""Flight logs -> policy-tick sequences of network inputs and x_t (step 1 of the package docstring)."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavrl_deploy.learning.finetune.config import FinetuneConfig, FinetuneError


@dataclass(frozen=True)
class FlightSequence:
    """One log's policy ticks: network inputs, x_t and sequence starts, and what reading it found."""

    path: Path
    sha256: str
    images: np.ndarray            # (L, 256, 256) uint8: depth.preprocess_depth of the tick's raw frame
    x_t: np.ndarray               # (L, state_dim) float32 (paper Eq. 4) as the daemon computed it
    starts: np.ndarray            # (L,) bool: the LSTM state is zero before this tick
    stamps_s: np.ndarray          # (L,) exposure stamps of the frames
    intrinsics: Any               # records.CameraIntrinsics of the raw frames
    warnings: tuple[str, ...] = ()
    input_mismatch_grey: float | None = None   # mean |ours - logged /depth/input| where both exist
    from_raw: int = 0             # ticks whose image is depth.py of the tick's own raw /depth frame
    from_input: int = 0           # ticks whose raw frame was not logged: the daemon's logged /depth/input
    from_nearest: int = 0         # ticks with neither: depth.py of the nearest raw frame within align_tol_s

    @property
    def n_steps(self) -> int:
        return int(len(self.images))


def camera_text(k) -> str:
    return f"{k.width_px}x{k.height_px} (fx {k.fx_px:g}, fy {k.fy_px:g}, cx {k.cx_px:g}, cy {k.cy_px:g})"


def read_flight_log(path: str | Path, spec, state_dim: int, cfg: FinetuneConfig = FinetuneConfig(),
                    policy_period_s: float = 0.1, gravity_align: Callable | None = None) -> FlightSequence:
    """A log's policy-tick sequence for fine-tuning; FinetuneError naming the file when it cannot give one.

    spec: the model's depth.DepthPreprocessSpec. gravity_align(depth_mm, intrinsics, q_enu_flu) -> depth_mm, when
    the flights re-projected depth into a level camera (the logged /state attitude at the tick is used).
    A truncated or damaged log gives its readable part with a warning.
    """
    from mavrl_deploy.depth import preprocess_depth
    from mavrl_deploy.flightlog.format import FlightLogError
    from mavrl_deploy.flightlog.reader import FlightLogReader
    from mavrl_deploy.manifest import sha256_file

    path = Path(path)
    if not path.is_file():
        raise FinetuneError(f"{path}: no such flight log")
    try:
        reader = FlightLogReader(path)
    except FlightLogError as exc:
        raise FinetuneError(str(exc)) from exc
    warnings: list[str] = []
    with reader:
        ticks = [(t, x) for t, x in reader.observations()]
        if state_dim > 0 and not ticks:
            summary = reader.summary()
            damage = "".join(f"; {p.kind}: {p}" for p in summary.problems)
            raise FinetuneError(f"{path}: no /x_t policy observations (topics: {', '.join(sorted(summary.topics)) or 'none'})"
                                f"{damage}; the model's LSTM takes x_t, so fine-tuning needs logs of flights the policy flew")
        states = {}
        if gravity_align is not None:
            states = {round(s.t_s, 6): s for s in reader.states("/state")}
        logged_inputs = {round(t, 6): img for t, img in reader.network_inputs()}
        raw: dict[float, np.ndarray] = {}     # exposure stamp -> depth.py's network input of that raw frame
        intrinsics = None
        n_depth = 0
        tick_stamps = np.array([t for t, _ in ticks], dtype=float)
        for frame in reader.depth_frames():
            n_depth += 1
            if intrinsics is None:
                intrinsics = frame.intrinsics
            elif frame.intrinsics != intrinsics:
                raise FinetuneError(f"{path}: the camera changes mid-log at {frame.stamp_s:.3f} s, from "
                                    f"{camera_text(intrinsics)} to {camera_text(frame.intrinsics)}; split the log or "
                                    "fine-tune on logs of one camera")
            if state_dim > 0:
                # Only frames a tick can use, preprocessed at once (a 60 s log at 10 Hz holds ~600 raw frames of 0.8 MB).
                i = int(np.searchsorted(tick_stamps, frame.stamp_s))
                near = [abs(tick_stamps[j] - frame.stamp_s) for j in (i - 1, i) if 0 <= j < len(tick_stamps)]
                if not near or min(near) > cfg.align_tol_s:
                    continue
            depth_mm = frame.depth_mm
            if gravity_align is not None:
                # The attitude at the frame's exposure, as the daemon used it (its /state at the tick on this frame).
                st = states.get(round(frame.stamp_s, 6))
                if st is None or not np.all(np.isfinite(st.q_enu_flu)):
                    continue
                depth_mm = gravity_align(depth_mm, frame.intrinsics, st.q_enu_flu)
            try:
                raw[float(frame.stamp_s)] = preprocess_depth(depth_mm, frame.intrinsics, spec=spec)
            except ValueError as exc:
                raise FinetuneError(f"{path}: depth frame at {frame.stamp_s:.3f} s cannot be preprocessed: {exc}") from exc
        problems = list(reader.problems)
    for p in problems:
        if p.kind == "truncated":
            warnings.append(f"{path}: truncated ({p}); using the {len(ticks)} policy ticks before it")
        else:
            warnings.append(f"{path}: damaged ({p}); the readable part is used")
    if n_depth == 0:
        raise FinetuneError(f"{path}: no depth frames on /depth (with /depth/calibration); record flights with "
                            "[logging] depth_rate_hz > 0 (the policy period's rate, 10 Hz, or more)")
    if state_dim == 0 and not ticks:
        # A model without x_t: take one raw frame per policy period.
        last = -math.inf
        for t in sorted(raw):
            if t - last >= 0.9 * policy_period_s:
                ticks.append((t, np.zeros(0)))
                last = t
    raw_t = np.array(sorted(raw), dtype=float)
    images, xs, stamps, starts = [], [], [], []
    mismatch = []
    skipped = 0
    counts = {"raw": 0, "input": 0, "nearest": 0}
    prev_t = -math.inf
    pending_start = True
    for t, x in ticks:
        if t - prev_t > cfg.gap_s:
            pending_start = True
        prev_t = t
        if state_dim > 0 and (len(x) != state_dim or not np.all(np.isfinite(x))):
            skipped += 1
            pending_start = True    # the sequence the LSTM saw has a hole here: do not bridge it
            continue
        j = -1
        if len(raw_t):
            j = int(np.searchsorted(raw_t, t))
            j = min((k for k in (j - 1, j) if 0 <= k < len(raw_t)), key=lambda k: abs(raw_t[k] - t))
        exact = j >= 0 and abs(raw_t[j] - t) < 1e-6
        logged = logged_inputs.get(round(t, 6))
        if exact or (logged is None and j >= 0 and abs(raw_t[j] - t) <= cfg.align_tol_s):
            # The tick's own frame (or, without the daemon's input for it, the nearest logged frame) through depth.py.
            img = raw[float(raw_t[j])]
            if exact and logged is not None and logged.shape == img.shape:
                mismatch.append(float(np.abs(logged.astype(np.int16) - img.astype(np.int16)).mean()))
            counts["raw" if exact else "nearest"] += 1
        elif logged is not None and logged.shape == (spec.size_px, spec.size_px):
            # The raw frame was not logged (/depth is rate-limited) but the network input the daemon fed is.
            img = logged
            counts["input"] += 1
        else:
            skipped += 1
            pending_start = True
            continue
        images.append(img)
        xs.append(np.asarray(x, dtype=np.float32)[:state_dim] if state_dim else np.zeros(0, np.float32))
        stamps.append(t)
        starts.append(pending_start)
        pending_start = False
    if skipped:
        warnings.append(f"{path}: {skipped} of {len(ticks)} policy ticks had neither their raw depth frame, the logged "
                        f"network input, nor a raw frame within {cfg.align_tol_s * 1e3:.0f} ms (or no usable x_t); they "
                        "were left out and the LSTM is reset after each gap")
    if len(images) < cfg.min_steps_per_log:
        damage = "".join(f"; {p.kind}: {p}" for p in problems)
        raise FinetuneError(f"{path}: only {len(images)} usable policy ticks ({n_depth} depth frames, {len(ticks)} ticks)"
                            f"{damage}; at least {cfg.min_steps_per_log} are needed (the LSTM horizon is T steps of "
                            f"{policy_period_s:g} s)")
    mismatch_grey = float(np.mean(mismatch)) if mismatch else None
    if mismatch_grey is not None and mismatch_grey > 0.5:
        warnings.append(f"{path}: depth.py's preprocessing of the raw frames differs from the network input the daemon "
                        f"logged (/depth/input) by {mismatch_grey:.2f} grey levels on average: the flight used another "
                        "preprocessing (gravity alignment? another model's spec?)")
    return FlightSequence(path, sha256_file(path), np.stack(images), np.stack(xs).astype(np.float32),
                          np.asarray(starts, dtype=bool), np.asarray(stamps, dtype=float), intrinsics, tuple(warnings),
                          mismatch_grey, counts["raw"], counts["input"], counts["nearest"])


def load_flight_logs(paths: list[str | Path], spec, state_dim: int, cfg: FinetuneConfig = FinetuneConfig(), *,
                     expected_camera=None, skip_bad: bool = False, policy_period_s: float = 0.1,
                     gravity_align: Callable | None = None, warn: Callable[[str], None] = print,
                     progress: bool = False) -> list[FlightSequence]:
    """Every log as a FlightSequence; all must share one camera (expected_camera, else the first log's).

    A bad log raises FinetuneError, or with skip_bad is left out with a warning; fewer than two usable logs
    (the held-out split is by flight) always raise.
    """
    from tqdm import tqdm

    if not paths:
        raise FinetuneError("no flight logs given (--logs A.mcap [B.mcap ...])")
    seen: dict[str, Path] = {}
    out: list[FlightSequence] = []
    for p in tqdm(list(paths), desc="reading logs", unit="log", disable=not progress, file=sys.stderr):
        try:
            seq = read_flight_log(p, spec, state_dim, cfg, policy_period_s, gravity_align)
            ref = expected_camera if expected_camera is not None else (out[0].intrinsics if out else None)
            if ref is not None and seq.intrinsics != ref:
                what = "the drone config's [camera]" if expected_camera is not None else f"the first log ({out[0].path})"
                raise FinetuneError(f"{seq.path}: camera {camera_text(seq.intrinsics)}, but {what} is {camera_text(ref)}; "
                                    "fine-tune on logs from the camera mode the model will fly with")
            if seq.sha256 in seen:
                raise FinetuneError(f"{seq.path}: the same file as {seen[seq.sha256]} (sha256 {seq.sha256[:12]}...); "
                                    "a flight must not be in both the training and the held-out set")
        except FinetuneError as exc:
            if not skip_bad:
                raise
            warn(f"finetune: warning: skipped: {exc}")
            continue
        seen[seq.sha256] = seq.path
        for w in seq.warnings:
            warn(f"finetune: warning: {w}")
        out.append(seq)
    if len(out) < 2:
        raise FinetuneError(f"{len(out)} usable flight log(s) of {len(paths)}; at least 2 are needed, because the "
                            "held-out set (early stopping, the before/after errors) is whole flights")
    return out


def split_flights(seqs: list[FlightSequence], held_out_fraction: float) -> tuple[list[FlightSequence], list[FlightSequence]]:
    """(train, held-out) by flight: the last ceil(fraction x n) logs, at least one, never all."""
    if len(seqs) < 2:
        raise FinetuneError(f"need at least 2 flights for a held-out split by flight, got {len(seqs)}")
    n_val = min(len(seqs) - 1, max(1, math.ceil(held_out_fraction * len(seqs))))
    return seqs[:-n_val], seqs[-n_val:]
