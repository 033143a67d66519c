"""Fine-tune a model's encoder (VAE, then memory LSTM) on logged flights with the policy frozen (paper §V: the reality gap).

The paper crossed the sim-to-real gap by fine-tuning the VAE and the LSTM on real depth and keeping the
policy. `run_finetune` does that over MCAP flight logs:

1. Read every log through `flightlog.reader.FlightLogReader` (tolerant of truncated/damaged files): the policy
   ticks (/x_t, stamped with the exposure time of the frame the daemon used) give the timeline. A tick's
   image is its raw /depth frame run through `depth.preprocess_depth` with the MODEL's preprocessing spec
   (the function and parameters the daemon feeds the encoder with); where /depth's rate limit left that
   frame out, the daemon's own logged network input (/depth/input) at that stamp; failing both, the nearest
   raw frame within `align_tol_s`. Where a raw frame and the logged input exist for the same tick they are
   compared and a difference is reported. A new sequence (LSTM state reset) starts at the first tick and
   after a pause in the ticks longer than `gap_s` (the daemon resets the memory whenever it enters the
   avoid phase).
2. Split by flight: the last ceil(held_out_fraction x n) logs (at least one) are held out.
3. Stage 1: the VAE from the model's weights, paper Eq. 1 (beta, horizontal flips, Adam) on the training
   flights' images; early stopping on the held-out images' Eq. 1 loss (the parent's own loss is the
   first "best", so a fine-tune that does not help keeps the parent's weights).
4. Stage 2: the LSTM and its reconstruction head from the model's weights, with the new encoder (and its
   decoder) frozen, on whole flight sequences, the model's own T and reconstruction terms (paper Eq. 2);
   early stopping on the held-out flights.
5. Table II (mean +- std over held-out images of the per-image mean absolute error, grey levels 0-255) of
   the past/current/future reconstructions, parent vs fine-tuned, and a reconstruction figure (paper
   Fig. 2b: original vs reconstructed past and current image).
6. Export through `learning.export.export_model` (ONNX, parity on held-out logged sequences, manifest with
   the parent model, MODEL_CARD.md, torch/), then the fine-tuning record (log sha256s, before/after errors)
   is added to the manifest's `extra.finetune` and the model card, and the folder re-hashed.

The policy's weights are copied byte for byte. Every stage checkpoints (train_state.pt) and resumes.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from mavrl_deploy.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.runio import append_csv, plot_curves, read_json, write_json
from mavrl_deploy.learning.train_memory import TERM_NAMES, recon_loss, run_lstm, valid_targets
from mavrl_deploy.learning.vae import VAE, vae_loss

TORCH_FILES = ("vae.pt", "memory.pt", "policy.pt", "config.json")
FORMAT = "mavrl-finetune-v1"


class FinetuneError(ValueError):
    """Bad input to the fine-tuning (a log, the model folder, the output folder): the message names it."""


@dataclass(frozen=True)
class FinetuneConfig:
    """Budgets and hyper-parameters of `mavrl finetune` (defaults: ~5 minutes of logs in a few CPU minutes)."""

    held_out_fraction: float = 0.2   # of the flights (by flight, never by frame), at least one
    min_steps_per_log: int = 30      # usable policy ticks below which a log is rejected (3 x T = 3 s at 10 Hz)
    min_train_steps: int = 100       # policy ticks over all training flights below which nothing is trained
    gap_s: float = 0.35              # a pause in the policy ticks longer than this starts a new sequence
    align_tol_s: float = 0.05        # raw /depth frame to policy tick: at most this far apart (half a policy step)
    # stage 1: VAE (paper Eq. 1)
    vae_learning_rate: float = 1e-4  # a tenth of training's: the start is already a trained VAE
    vae_batch_size: int = 32
    vae_beta: float = 1.0
    vae_flip_prob: float = 0.5
    vae_eval_every_batches: int = 40
    vae_patience: int = 4
    vae_max_batches: int = 1200
    vae_max_minutes: float = 6.0
    vae_val_images: int = 400        # evenly spaced held-out images for the early-stopping loss
    autocast_bf16: bool = True       # VAE forward/backward convolutions in bf16 (train_vae does the same)
    # stage 2: memory LSTM (paper Eq. 2) with the new encoder frozen
    memory_learning_rate: float = 3e-4
    memory_batch_seqs: int = 4       # whole flights per batch
    memory_targets_per_seq: int = 16
    memory_eval_every_batches: int = 25
    memory_patience: int = 4
    memory_max_batches: int = 600
    memory_max_minutes: float = 4.0
    eval_max_targets: int = 1000     # Table II targets over the held-out flights (evenly spaced)
    seed: int = 0
    # One torch thread, as the training stages default to: on a loaded 2-core machine two threads made a VAE batch
    # ~10x slower (their barriers wait on descheduled threads); 0 = torch's default.
    torch_threads: int = 1

    def __post_init__(self) -> None:
        checks = {"held_out_fraction": 0.0 < self.held_out_fraction < 1.0, "min_steps_per_log": self.min_steps_per_log >= 2,
                  "min_train_steps": self.min_train_steps >= 1, "gap_s": self.gap_s > 0, "align_tol_s": self.align_tol_s >= 0,
                  "vae_batch_size": self.vae_batch_size >= 1, "vae_eval_every_batches": self.vae_eval_every_batches >= 1,
                  "memory_batch_seqs": self.memory_batch_seqs >= 1, "memory_targets_per_seq": self.memory_targets_per_seq >= 1,
                  "memory_eval_every_batches": self.memory_eval_every_batches >= 1,
                  "eval_max_targets": self.eval_max_targets >= 1,
                  "vae_max_batches": self.vae_max_batches >= 0, "memory_max_batches": self.memory_max_batches >= 0,
                  "torch_threads": self.torch_threads >= 0}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise FinetuneError(f"FinetuneConfig: {bad[0]} = {getattr(self, bad[0])!r} is out of range")


TINY_CONFIG = FinetuneConfig(min_steps_per_log=12, min_train_steps=12, vae_batch_size=4, vae_eval_every_batches=2,
                             vae_patience=2, vae_max_batches=4, vae_val_images=16, memory_batch_seqs=2,
                             memory_targets_per_seq=4, memory_eval_every_batches=2, memory_patience=2,
                             memory_max_batches=4, eval_max_targets=24)


# ------------------------------------------------------------------------------------------ reading logs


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


def _camera_text(k) -> str:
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
                                    f"{_camera_text(intrinsics)} to {_camera_text(frame.intrinsics)}; split the log or "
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
                raise FinetuneError(f"{seq.path}: camera {_camera_text(seq.intrinsics)}, but {what} is {_camera_text(ref)}; "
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


# ------------------------------------------------------------------------------------------ the model folder


def torch_weights_dir(model_dir: str | Path, torch_dir: str | Path | None = None) -> Path:
    """The folder with vae.pt, memory.pt, policy.pt, config.json for `model_dir` (MODEL/torch unless given)."""
    d = Path(torch_dir) if torch_dir is not None else Path(model_dir) / "torch"
    missing = [f for f in TORCH_FILES if not (d / f).is_file()]
    if missing:
        raise FinetuneError(
            f"{d}: missing {', '.join(missing)}. Fine-tuning needs the model's torch weights (ONNX graphs cannot be "
            f"trained): a model exported by `mavrl export` carries them in its torch/ subfolder; re-export it with "
            f"`mavrl export --checkpoint CHECKPOINT_DIR --out {model_dir}`, or pass --torch DIR with "
            f"{', '.join(TORCH_FILES)}")
    return d


def check_out_dir(out_dir: Path, model_dir: Path, overwrite: bool,
                  inputs: list[tuple[str, Path | None]] | None = None) -> None:
    """learning/output_folder.py's rules, as a FinetuneError: `inputs` names every other path the run reads."""
    from mavrl_deploy.learning.output_folder import OutputFolderError, check_output_folder

    if out_dir.resolve() == model_dir.resolve():
        raise FinetuneError(f"{out_dir}: is the parent model itself; write the fine-tuned model to a new folder (--out)")
    try:
        check_output_folder(out_dir, [("--model", model_dir), *(inputs or [])], overwrite)
    except OutputFolderError as exc:
        raise FinetuneError(str(exc)) from None


# ------------------------------------------------------------------------------------------ data packing


@dataclass
class Packed:
    """Flights concatenated: images (N,256,256) u8, x (N,state) f32, starts (N,) bool, offsets (n+1,)."""

    images: np.ndarray
    x: np.ndarray
    starts: np.ndarray
    offsets: np.ndarray

    @property
    def n_flights(self) -> int:
        return len(self.offsets) - 1

    def flight(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))


def pack(seqs: list[FlightSequence]) -> Packed:
    offsets = np.concatenate([[0], np.cumsum([s.n_steps for s in seqs])]).astype(np.int64)
    starts = np.concatenate([s.starts for s in seqs])
    starts[offsets[:-1]] = True
    return Packed(np.concatenate([s.images for s in seqs]), np.concatenate([s.x_t for s in seqs]).astype(np.float32),
                  starts, offsets)


def target_mask(p: Packed, terms: tuple[bool, bool, bool], horizon: int) -> np.ndarray:
    """(N,) bool: tick t can be an Eq. 2 target (t-T and/or t+T, where enabled, in t's sequence of t's flight)."""
    out = np.zeros(len(p.starts), dtype=bool)
    for i in range(p.n_flights):
        sl = p.flight(i)
        out[sl] = valid_targets(p.starts[sl][None], terms, horizon)[0]
    return out


def _imgs(images: np.ndarray, idx: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images[idx]).unsqueeze(1).float().div_(255.0)


def encode_images(vae: VAE, images: np.ndarray, batch: int = 64) -> np.ndarray:
    """mu (N, z) float32 of uint8 images (N, 256, 256), fp32."""
    vae.eval()
    out = np.empty((len(images), vae.latent_dim), dtype=np.float32)
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            out[s:s + batch] = vae.encode(_imgs(images, np.arange(s, min(s + batch, len(images)))))[0].numpy()
    return out


def _padded(p: Packed, lat: np.ndarray, flights: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, Lmax, z), (B, Lmax, state), (B, Lmax) starts for whole flights; padding steps are their own sequences."""
    lengths = [int(p.offsets[i + 1] - p.offsets[i]) for i in flights]
    lmax = max(lengths)
    b = len(flights)
    z = np.zeros((b, lmax, lat.shape[1]), np.float32)
    x = np.zeros((b, lmax, p.x.shape[1]), np.float32)
    st = np.ones((b, lmax), bool)
    for r, (i, n) in enumerate(zip(flights, lengths, strict=True)):
        sl = p.flight(int(i))
        z[r, :n], x[r, :n], st[r, :n] = lat[sl], p.x[sl], p.starts[sl]
    return torch.from_numpy(z), torch.from_numpy(x), torch.from_numpy(st)


# ------------------------------------------------------------------------------------------ evaluation (Table II)


def eval_targets(p: Packed, terms: tuple[bool, bool, bool], horizon: int, max_targets: int) -> np.ndarray:
    """Evenly spaced global indices of valid targets over all flights of p (deterministic)."""
    valid = np.flatnonzero(target_mask(p, terms, horizon))
    if len(valid) == 0:
        raise FinetuneError(f"the held-out flights have no tick with its t-{horizon} image in the same sequence; "
                            "they are too short for the model's horizon T")
    if len(valid) > max_targets:
        valid = valid[np.linspace(0, len(valid) - 1, max_targets).round().astype(np.int64)]
    return valid


def memory_latents(memory: MemoryLSTM, p: Packed, lat: np.ndarray) -> np.ndarray:
    """z_t (N, hidden) for every tick, each flight from a zero state with its resets (run_lstm of stage 4)."""
    memory.eval()
    out = np.empty((len(lat), memory.hidden_dim), np.float32)
    with torch.inference_mode():
        for i in range(p.n_flights):
            sl = p.flight(i)
            z, x, st = _padded(p, lat, np.array([i]))
            out[sl] = run_lstm(memory, z, x, st)[0].numpy()
    return out


def table2(vae: VAE, memory: MemoryLSTM, p: Packed, targets: np.ndarray, lat: np.ndarray | None = None,
           keep_examples: int = 0) -> dict[str, Any]:
    """Held-out Eq. 2 loss and, per trained term, per-image mean |error| in grey levels (mean, std): paper Table II."""
    vae.eval()
    if lat is None:
        lat = encode_images(vae, p.images)
    z = memory_latents(memory, p, lat)
    errs: dict[str, list[float]] = {}
    loss = 0.0
    examples: dict[str, np.ndarray] = {}
    with torch.inference_mode():
        rec_lat = memory.reconstruct_latents(torch.from_numpy(z[targets]))
        for i, (name, on) in enumerate(zip(TERM_NAMES, memory.recon_terms, strict=True)):
            if not on:
                continue
            shift = (i - 1) * memory.horizon_steps
            errs[name] = []
            for s in range(0, len(targets), 64):
                tgt = _imgs(p.images, targets[s:s + 64] + shift)
                pred = vae.decode(rec_lat[s:s + 64, i])
                loss += float(F.mse_loss(pred, tgt, reduction="sum")) / (tgt[0].numel() * len(targets))
                errs[name] += ((pred - tgt).abs().flatten(1).mean(1) * 255.0).tolist()
                if s == 0 and keep_examples:
                    examples[name] = (pred[:keep_examples, 0].numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
    table = {n: (float(np.mean(v)), float(np.std(v))) for n, v in errs.items()}
    return {"loss": loss, "table": table, "n_targets": int(len(targets)), "examples": examples}


def vae_heldout_loss(vae: VAE, images: np.ndarray, batch: int = 64) -> dict[str, float]:
    """Mean Eq. 1 loss (with mu, no sampling) and mean |error| in grey levels of the VAE's own reconstruction."""
    vae.eval()
    tot = mae = 0.0
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            x = _imgs(images, np.arange(s, min(s + batch, len(images))))
            mu, logvar = vae.encode(x)
            recon = vae.decode(mu)
            tot += float(vae_loss(recon, x, mu, logvar)[0]) * len(x)
            mae += float((recon - x).abs().mean()) * 255.0 * len(x)
    return {"loss": tot / len(images), "mae_grey": mae / len(images)}


# ------------------------------------------------------------------------------------------ the two stages


def _state_path(stage_dir: Path) -> Path:
    return stage_dir / "train_state.pt"


def _save_state(stage_dir: Path, module: torch.nn.Module, opt, st: dict, rng: np.random.Generator) -> None:
    tmp = stage_dir / ".train_state.tmp.pt"
    torch.save({"model": module.state_dict(), "optimizer": opt.state_dict(), "state": st, "rng": rng.bit_generator.state}, tmp)
    tmp.replace(_state_path(stage_dir))


def _save_best(module: torch.nn.Module, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({k: v.detach().to(torch.float32).contiguous().clone() for k, v in module.state_dict().items()}, tmp)
    tmp.replace(path)


def _budget_stop(st: dict, max_batches: int, max_minutes: float, patience: int, elapsed_s: float) -> str:
    if st["bad"] >= patience:
        return f"early stop: {patience} validations without improvement"
    if st["batches"] >= max_batches:
        return f"max_batches {max_batches}"
    if elapsed_s >= max_minutes * 60.0:
        return f"max_minutes {max_minutes:g}"
    return ""


def finetune_vae(vae: VAE, train: Packed, val_images: np.ndarray, cfg: FinetuneConfig, stage_dir: Path,
                 log: Callable[[str], None] = print, progress: bool = False) -> dict[str, Any]:
    """Stage 1 (paper Eq. 1) from `vae`'s weights; the best held-out weights end in `vae` and stage_dir/vae.pt."""
    from tqdm import tqdm

    stage_dir.mkdir(parents=True, exist_ok=True)
    best_path = stage_dir / "vae.pt"
    if (stage_dir / "DONE").is_file():
        vae.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
        return read_json(stage_dir / "DONE")
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.vae_learning_rate)
    rng = np.random.default_rng([cfg.seed, 1])
    st: dict[str, Any] = {"batches": 0, "bad": 0, "elapsed_s": 0.0}
    if _state_path(stage_dir).is_file():
        saved = torch.load(_state_path(stage_dir), map_location="cpu", weights_only=False)
        vae.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        st = saved["state"]
        rng.bit_generator.state = saved["rng"]
        log(f"finetune: VAE resumed at batch {st['batches']} (best held-out loss {st['best_val']:.1f})")
    else:
        ev = vae_heldout_loss(vae, val_images)
        st.update(best_val=ev["loss"], parent_val=ev["loss"], parent_mae_grey=ev["mae_grey"], best_mae_grey=ev["mae_grey"],
                  best_batch=0)
        _save_best(vae, best_path)
        _save_state(stage_dir, vae, opt, st, rng)
        log(f"finetune: VAE parent held-out loss {ev['loss']:.1f} (|err| {ev['mae_grey']:.2f} grey)")
    t0, e0 = time.monotonic(), st["elapsed_s"]
    bar = tqdm(total=cfg.vae_max_batches, initial=st["batches"], desc="stage 1 VAE", unit="batch", disable=not progress,
               file=sys.stderr)
    run_loss: list[float] = []
    while not (stop := _budget_stop(st, cfg.vae_max_batches, cfg.vae_max_minutes, cfg.vae_patience, e0 + time.monotonic() - t0)):
        vae.train()
        idx = rng.integers(0, len(train.images), cfg.vae_batch_size)
        x = _imgs(train.images, idx)
        flip = torch.from_numpy(rng.uniform(size=cfg.vae_batch_size) < cfg.vae_flip_prob)
        if flip.any():
            x[flip] = torch.flip(x[flip], dims=[3])   # as stage 3: a mirrored view is as plausible as the original
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast_bf16):
            recon, mu, logvar = vae(x)
        loss = vae_loss(recon.float(), x, mu.float(), logvar.float(), cfg.vae_beta)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        run_loss.append(float(loss.detach()))
        st["batches"] += 1
        bar.update(1)
        if st["batches"] % cfg.vae_eval_every_batches == 0:
            ev = vae_heldout_loss(vae, val_images)
            improved = ev["loss"] < st["best_val"]
            if improved:
                st.update(best_val=ev["loss"], best_mae_grey=ev["mae_grey"], best_batch=st["batches"], bad=0)
                _save_best(vae, best_path)
            else:
                st["bad"] += 1
            st["elapsed_s"] = e0 + time.monotonic() - t0
            _save_state(stage_dir, vae, opt, st, rng)
            append_csv(stage_dir / "progress.csv", {"batches": st["batches"], "train_loss": float(np.mean(run_loss)),
                                                    "val_loss": ev["loss"], "val_mae_grey": ev["mae_grey"],
                                                    "elapsed_s": st["elapsed_s"]})
            plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "batches",
                        ["train_loss", "val_loss", "val_mae_grey"], "fine-tune stage 1: VAE (paper Eq. 1)")
            bar.set_postfix(val=f"{ev['loss']:.0f}", err=f"{ev['mae_grey']:.2f}", best=st["best_batch"])
            run_loss = []
    bar.close()
    st["elapsed_s"] = e0 + time.monotonic() - t0
    vae.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
    summary = {"stop": stop, "batches": st["batches"], "best_batch": st["best_batch"], "parent_val_loss": st["parent_val"],
               "best_val_loss": st["best_val"], "parent_mae_grey": st["parent_mae_grey"], "best_mae_grey": st["best_mae_grey"],
               "elapsed_s": st["elapsed_s"]}
    write_json(stage_dir / "DONE", summary)
    log(f"finetune: VAE done ({stop}) after {st['batches']} batches; held-out loss {st['parent_val']:.1f} -> "
        f"{st['best_val']:.1f} (|err| {st['parent_mae_grey']:.2f} -> {st['best_mae_grey']:.2f} grey), best at batch "
        f"{st['best_batch']}")
    return summary


def finetune_memory(memory: MemoryLSTM, vae: VAE, train: Packed, val: Packed, cfg: FinetuneConfig, stage_dir: Path,
                    log: Callable[[str], None] = print, progress: bool = False) -> dict[str, Any]:
    """Stage 2 (paper Eq. 2) from `memory`'s weights, `vae` frozen; best held-out weights end in `memory`."""
    from tqdm import tqdm

    stage_dir.mkdir(parents=True, exist_ok=True)
    best_path = stage_dir / "memory.pt"
    if (stage_dir / "DONE").is_file():
        memory.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
        return read_json(stage_dir / "DONE")
    for prm in vae.parameters():
        prm.requires_grad_(False)
    vae.eval()
    terms, horizon = memory.recon_terms, memory.horizon_steps
    lat_path = stage_dir / "latents.npz"
    if lat_path.is_file():
        with np.load(lat_path) as d:
            lat_train, lat_val = d["train"], d["val"]
    else:
        lat_train, lat_val = encode_images(vae, train.images), encode_images(vae, val.images)
        np.savez(stage_dir / ".latents.tmp.npz", train=lat_train, val=lat_val)
        (stage_dir / ".latents.tmp.npz").replace(lat_path)
    valid = target_mask(train, terms, horizon)
    val_targets = eval_targets(val, terms, horizon, min(400, cfg.eval_max_targets))
    trainable = [i for i in range(train.n_flights) if valid[train.flight(i)].any()]
    if not trainable:
        raise FinetuneError(f"no training flight has a tick with its t-{horizon} image in the same sequence; the flights "
                            "are too short for the model's horizon T")
    opt = torch.optim.Adam(memory.parameters(), lr=cfg.memory_learning_rate)
    rng = np.random.default_rng([cfg.seed, 2])
    st: dict[str, Any] = {"batches": 0, "bad": 0, "elapsed_s": 0.0}
    if _state_path(stage_dir).is_file():
        saved = torch.load(_state_path(stage_dir), map_location="cpu", weights_only=False)
        memory.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        st = saved["state"]
        rng.bit_generator.state = saved["rng"]
        log(f"finetune: LSTM resumed at batch {st['batches']}")
    else:
        ev = table2(vae, memory, val, val_targets, lat_val)
        st.update(best_val=ev["loss"], parent_val=ev["loss"], best_batch=0)
        _save_best(memory, best_path)
        _save_state(stage_dir, memory, opt, st, rng)
        log(f"finetune: LSTM (parent weights, new encoder) held-out Eq. 2 loss {ev['loss']:.5f}")
    t0, e0 = time.monotonic(), st["elapsed_s"]
    bar = tqdm(total=cfg.memory_max_batches, initial=st["batches"], desc="stage 2 LSTM", unit="batch",
               disable=not progress, file=sys.stderr)
    run_loss: list[float] = []
    while not (stop := _budget_stop(st, cfg.memory_max_batches, cfg.memory_max_minutes, cfg.memory_patience,
                                    e0 + time.monotonic() - t0)):
        memory.train()
        flights = rng.choice(trainable, size=min(cfg.memory_batch_seqs, len(trainable)), replace=False)
        bi, ti = [], []
        for r, i in enumerate(flights):
            cand = np.flatnonzero(valid[train.flight(int(i))])
            pick = rng.choice(cand, size=min(cfg.memory_targets_per_seq, len(cand)), replace=False)
            bi += [r] * len(pick)
            ti += pick.tolist()
        bi_t, ti_t = torch.tensor(bi), torch.tensor(ti)
        z, x, starts = _padded(train, lat_train, flights)
        zt = run_lstm(memory, z, x, starts)
        rec_lat = memory.reconstruct_latents(zt[bi_t, ti_t])
        glob = train.offsets[flights[np.asarray(bi)]] + np.asarray(ti)
        loss = recon_loss(vae, rec_lat, terms, lambda i, g=glob: _imgs(train.images, g + (i - 1) * horizon))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(memory.parameters(), 1.0)
        opt.step()
        run_loss.append(float(loss.detach()))
        st["batches"] += 1
        bar.update(1)
        if st["batches"] % cfg.memory_eval_every_batches == 0:
            ev = table2(vae, memory, val, val_targets, lat_val)
            improved = ev["loss"] < st["best_val"]
            if improved:
                st.update(best_val=ev["loss"], best_batch=st["batches"], bad=0)
                _save_best(memory, best_path)
            else:
                st["bad"] += 1
            st["elapsed_s"] = e0 + time.monotonic() - t0
            _save_state(stage_dir, memory, opt, st, rng)
            row = {"batches": st["batches"], "train_loss": float(np.mean(run_loss)), "val_loss": ev["loss"],
                   "elapsed_s": st["elapsed_s"]}
            row.update({f"val_err_{n}_grey": ev["table"].get(n, (math.nan, 0.0))[0] for n in TERM_NAMES})
            append_csv(stage_dir / "progress.csv", row)
            plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "batches",
                        ["train_loss", "val_loss"] + [f"val_err_{n}_grey" for n in TERM_NAMES],
                        "fine-tune stage 2: memory LSTM (paper Eq. 2)")
            bar.set_postfix(val=f"{ev['loss']:.5f}", best=st["best_batch"])
            run_loss = []
    bar.close()
    st["elapsed_s"] = e0 + time.monotonic() - t0
    memory.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
    summary = {"stop": stop, "batches": st["batches"], "best_batch": st["best_batch"], "parent_val_loss": st["parent_val"],
               "best_val_loss": st["best_val"], "elapsed_s": st["elapsed_s"]}
    write_json(stage_dir / "DONE", summary)
    log(f"finetune: LSTM done ({stop}) after {st['batches']} batches; held-out Eq. 2 loss {st['parent_val']:.5f} -> "
        f"{st['best_val']:.5f}, best at batch {st['best_batch']}")
    return summary


# ------------------------------------------------------------------------------------------ figure, report


def plot_reconstructions(path: Path, val: Packed, targets: np.ndarray, horizon: int, before: dict, after: dict,
                         n: int = 4) -> None:
    """Paper Fig. 2b style: per row one held-out tick; original and reconstructed (parent, fine-tuned) past and current."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terms = [t for t in ("past", "current", "future") if t in before["examples"] and t in after["examples"]]
    n = min(n, len(targets), *(len(before["examples"][t]) for t in terms))
    rows = np.linspace(0, n - 1, n).astype(int)
    shift = {"past": -horizon, "current": 0, "future": horizon}
    label = {"past": f"I(t-{horizon})", "current": "I(t)", "future": f"I(t+{horizon})"}
    cols = [(t, kind) for t in terms for kind in ("original", "parent", "fine-tuned")]
    fig, axes = plt.subplots(n, len(cols), figsize=(1.9 * len(cols), 1.95 * n), squeeze=False)
    for r, k in enumerate(rows):
        for c, (t, kind) in enumerate(cols):
            if kind == "original":
                img = val.images[targets[k] + shift[t]]
            else:
                img = (before if kind == "parent" else after)["examples"][t][k]
            ax = axes[r, c]
            ax.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{label[t]} {kind}", fontsize=8)
    fig.suptitle("held-out reconstructions from the LSTM latent z_t: original, parent model, fine-tuned", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)


def error_lines(before: dict[str, tuple[float, float]], after: dict[str, tuple[float, float]]) -> list[str]:
    """`finetune_<term>_err_before=` / `_after=` / `_drop_pct=` (and the stds) for every trained term."""
    lines = []
    for n in TERM_NAMES:
        if n in before and n in after:
            b, a = before[n][0], after[n][0]
            lines += [f"finetune_{n}_err_before={b:.2f}", f"finetune_{n}_err_before_std={before[n][1]:.2f}",
                      f"finetune_{n}_err_after={a:.2f}", f"finetune_{n}_err_after_std={after[n][1]:.2f}",
                      f"finetune_{n}_err_drop_pct={100.0 * (b - a) / b if b > 0 else 0.0:.1f}"]
    return lines


def table2_markdown(before: dict, after: dict, horizon: int, n_targets: int, n_flights: int) -> str:
    label = {"past": f"I_t-{horizon}", "current": "I_t", "future": f"I_t+{horizon}"}
    lines = [f"Held-out reconstruction error of the LSTM latent ({n_targets} targets over {n_flights} held-out flight(s); "
             "per-image mean absolute error in grey levels 0-255, mean +- std over images, paper Table II format)", "",
             "| image | parent | fine-tuned | change |", "|---|---|---|---|"]
    for n in TERM_NAMES:
        if n in before and n in after:
            b, a = before[n], after[n]
            lines.append(f"| {label[n]} | {b[0]:.2f} +- {b[1]:.2f} | {a[0]:.2f} +- {a[1]:.2f} | "
                         f"{100.0 * (a[0] - b[0]) / b[0]:+.1f}% |")
        else:
            lines.append(f"| {label[n]} | not trained (lambda = 0) | | |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ the command's body


@dataclass(frozen=True)
class FinetuneReport:
    """What run_finetune did and measured."""

    out_dir: Path
    run_dir: Path
    before: dict[str, tuple[float, float]]     # Table II of the parent on the held-out flights
    after: dict[str, tuple[float, float]]      # and of the fine-tuned encoder + LSTM
    n_targets: int
    train_flights: tuple[str, ...]
    held_out_flights: tuple[str, ...]
    train_steps: int
    held_out_steps: int
    minutes: float                             # wall time of reading + both stages (not the export)
    figure: Path
    lines: tuple[str, ...] = field(default_factory=tuple)


def _log_record(seq: FlightSequence, split: str) -> dict[str, Any]:
    return {"file": seq.path.name, "path": str(seq.path), "sha256": seq.sha256, "policy_ticks": seq.n_steps,
            "sequences": int(seq.starts.sum()), "split": split, "camera": _camera_text(seq.intrinsics),
            "warnings": list(seq.warnings)}


def _save_data(path: Path, train: list[FlightSequence], val: list[FlightSequence], records: list[dict]) -> None:
    arrays = {}
    for tag, seqs in (("train", train), ("val", val)):
        p = pack(seqs)
        arrays.update({f"{tag}_images": p.images, f"{tag}_x": p.x, f"{tag}_starts": p.starts, f"{tag}_offsets": p.offsets})
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    write_json(path.with_suffix(".json"), {"format": FORMAT, "logs": records})


def _load_data(path: Path) -> tuple[Packed, Packed, list[dict]]:
    with np.load(path) as d:
        packs = [Packed(d[f"{t}_images"], d[f"{t}_x"], d[f"{t}_starts"], d[f"{t}_offsets"]) for t in ("train", "val")]
    return packs[0], packs[1], read_json(path.with_suffix(".json"))["logs"]


def _finish_model_folder(folder: Path, record: dict[str, Any], card_section: str, figure: Path) -> None:
    """Add the fine-tuning record to manifest.extra and MODEL_CARD.md, the figure beside them, and re-hash."""
    from mavrl_deploy.manifest import hash_folder, read_manifest, write_manifest

    shutil.copy2(figure, folder / "finetune_reconstruction.png")
    card = folder / "MODEL_CARD.md"
    card.chmod(0o644)
    card.write_text(card.read_text(encoding="utf-8").rstrip("\n") + "\n\n" + card_section, encoding="utf-8")
    m = read_manifest(folder)
    write_manifest(folder, dataclasses.replace(m, files=hash_folder(folder), extra={**m.extra, "finetune": record}))
    for dirpath, _dirs, files in os.walk(folder):
        os.chmod(dirpath, 0o755)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o644)


def run_finetune(logs: list[str | Path], model_dir: str | Path, out_dir: str | Path, *, run_dir: str | Path | None = None,
                 cfg: FinetuneConfig = FinetuneConfig(), torch_dir: str | Path | None = None, resume: bool = False,
                 overwrite: bool = False, skip_bad: bool = False, expected_camera=None, gravity_align_camera=None,
                 name: str | None = None, export_steps: int = 200, fused: str = "auto", progress: bool = True,
                 print_fn: Callable[[str], None] = print) -> FinetuneReport:
    """The whole `mavrl finetune`: logs -> stage 1 (VAE) -> stage 2 (LSTM) -> Table II before/after -> export.

    run_dir holds the resumable state (default runs/finetune-<out name>); resume=True continues it (the logs
    must be the same files). gravity_align_camera: a config.CameraConfig whose mount re-projects each frame
    with the logged attitude, for flights flown with [policy] gravity_align = true. fused: export_model's choice
    of the fused step.onnx; export_steps: held-out ticks per parity sequence.
    """
    from mavrl_deploy.depth import DepthPreprocessSpec, camera_pose, relevel_depth
    from mavrl_deploy.learning.export import ExportError, export_model
    from mavrl_deploy.manifest import ManifestError, sha256_file, verify_model_dir

    t_start = time.monotonic()
    # Relative paths are the working directory's (model_location.py); absolute from here on, so the export's
    # checks and the final rename see the same folders however deep they run.
    model_dir, out_dir = Path(model_dir).absolute(), Path(out_dir).absolute()
    run_dir = Path(run_dir).absolute() if run_dir is not None else Path("runs").absolute() / f"finetune-{out_dir.name}"
    try:
        parent = verify_model_dir(model_dir)
    except ManifestError as exc:
        raise FinetuneError(f"--model {model_dir}: {exc}") from exc
    inputs = [("--run-dir", run_dir), ("--torch", Path(torch_dir) if torch_dir else None), *(("--logs", Path(p)) for p in logs)]
    check_out_dir(out_dir, model_dir, overwrite, inputs)
    tdir = torch_weights_dir(model_dir, torch_dir)
    try:
        vae, memory, actor, parent_cfg = load_checkpoint(tdir)
    except CheckpointError as exc:
        raise FinetuneError(str(exc)) from exc
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    spec = DepthPreprocessSpec.from_dict(parent.depth_preprocessing, f"{model_dir}/manifest.json: depth_preprocessing")
    period = float(parent.policy_period_s)
    state_path = run_dir / "finetune_state.json"
    if state_path.is_file() and not resume:
        raise FinetuneError(f"{run_dir}: a fine-tuning run exists there; pass --resume to continue it or use another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    data_path = run_dir / "data.npz"
    log_paths = [Path(p) for p in logs]
    if resume and data_path.is_file():
        train_p, val_p, records = _load_data(data_path)
        wanted = {r["sha256"] for r in records}
        have = set()
        for p in log_paths:
            if not p.is_file():
                raise FinetuneError(f"{p}: no such flight log")
            have.add(sha256_file(p))
        if not wanted <= have:
            raise FinetuneError(f"{run_dir}: the run being resumed used other logs ({', '.join(r['file'] for r in records)}); "
                                "pass the same --logs or use another --run-dir")
        print_fn(f"finetune: resuming {run_dir} ({train_p.n_flights} training, {val_p.n_flights} held-out flights)")
    else:
        align = None
        if gravity_align_camera is not None:
            cam = gravity_align_camera

            def align(depth_mm, intrinsics, q_enu_flu):
                _, q_cam = camera_pose(np.zeros(3), q_enu_flu, cam.position_body_m, cam.rpy_body_deg)
                return relevel_depth(depth_mm, intrinsics, q_cam)[0]
        seqs = load_flight_logs(log_paths, spec, memory.state_dim, cfg, expected_camera=expected_camera, skip_bad=skip_bad,
                                policy_period_s=period, gravity_align=align, warn=print_fn, progress=progress)
        train_s, val_s = split_flights(seqs, cfg.held_out_fraction)
        records = [_log_record(s, "train") for s in train_s] + [_log_record(s, "held-out") for s in val_s]
        train_p, val_p = pack(train_s), pack(val_s)
        if len(train_p.images) < cfg.min_train_steps:
            raise FinetuneError(f"the {train_p.n_flights} training flight(s) hold {len(train_p.images)} usable policy ticks; at "
                                f"least {cfg.min_train_steps} are needed (about {cfg.min_train_steps * period:.0f} s of "
                                "flight); record more flights")
        _save_data(data_path, train_s, val_s, records)
    write_json(state_path, {"format": FORMAT, "model": str(model_dir), "out": str(out_dir), "config": dataclasses.asdict(cfg)})
    horizon, terms = memory.horizon_steps, memory.recon_terms
    print_fn(f"finetune: {train_p.n_flights} training flights ({len(train_p.images)} policy ticks, "
             f"{len(train_p.images) * period / 60:.1f} min), {val_p.n_flights} held out ({len(val_p.images)} ticks); "
             f"T = {horizon}, terms {dict(zip(TERM_NAMES, terms, strict=True))}")
    targets = eval_targets(val_p, terms, horizon, cfg.eval_max_targets)
    parent_vae = VAE(vae.latent_dim)
    parent_vae.load_state_dict(vae.state_dict())
    parent_mem = MemoryLSTM(memory.z_dim, memory.state_dim, memory.hidden_dim, terms, horizon)
    parent_mem.load_state_dict(memory.state_dict())
    before = table2(parent_vae.eval(), parent_mem.eval(), val_p, targets, keep_examples=4)
    vidx = np.linspace(0, len(val_p.images) - 1, min(len(val_p.images), cfg.vae_val_images)).round().astype(np.int64)
    vae_summary = finetune_vae(vae, train_p, val_p.images[vidx], cfg, run_dir / "stage1_vae", print_fn, progress)
    mem_summary = finetune_memory(memory, vae, train_p, val_p, cfg, run_dir / "stage2_memory", print_fn, progress)
    after = table2(vae.eval(), memory.eval(), val_p, targets, keep_examples=4)
    figure = run_dir / "reconstruction.png"
    plot_reconstructions(figure, val_p, targets, horizon, before, after)
    minutes = (time.monotonic() - t_start) / 60.0
    lines = error_lines(before["table"], after["table"])
    md = table2_markdown(before["table"], after["table"], horizon, len(targets), val_p.n_flights)
    (run_dir / "table2.md").write_text(md, encoding="utf-8")
    record = {
        "format": FORMAT,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "parent_model": {"name": parent.name, "path": str(model_dir),
                         "manifest_sha256": sha256_file(model_dir / "manifest.json")},
        "logs": records,
        "held_out": {"flights": val_p.n_flights, "policy_ticks": int(len(val_p.images)), "targets": int(len(targets))},
        "train": {"flights": train_p.n_flights, "policy_ticks": int(len(train_p.images))},
        "table2_before": {k: list(v) for k, v in before["table"].items()},
        "table2_after": {k: list(v) for k, v in after["table"].items()},
        "stage1_vae": vae_summary, "stage2_memory": mem_summary,
        "policy": "unchanged: policy.pt copied from the parent byte for byte",
        "config": dataclasses.asdict(cfg),
        "minutes": minutes,
    }
    write_json(run_dir / "report.json", record)
    # The checkpoint for export: the parent's config (same network, preprocessing, x_t) with the fine-tuning recorded.
    ckpt = run_dir / "checkpoint"
    training = {"kind": "finetune (mavrl finetune: VAE Eq. 1, then LSTM Eq. 2 with the encoder frozen; policy frozen)",
                "parent": parent.name, "logs": [f"{r['file']} sha256 {r['sha256'][:16]} ({r['split']})" for r in records],
                "table2_before": record["table2_before"], "table2_after": record["table2_after"],
                "parent_training": parent_cfg.get("training")}
    config = {k: v for k, v in parent_cfg.items() if k not in ("network", "format")}
    config.update(training=training, finetune={k: record[k] for k in ("logs", "table2_before", "table2_after", "held_out")})
    save_checkpoint(ckpt, vae, memory, actor, config)
    shutil.copy2(tdir / "policy.pt", ckpt / "policy.pt")      # the policy is the parent's, to the byte
    sequences = []
    for i in range(min(2, val_p.n_flights)):
        sl = val_p.flight(i)
        n = min(export_steps, sl.stop - sl.start)
        sequences.append((np.ascontiguousarray(val_p.images[sl][:n]), np.ascontiguousarray(val_p.x[sl][:n])))
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.finetune-"))
    stage_model = stage / out_dir.name
    try:
        try:
            export_model(ckpt, stage_model, name=name or out_dir.name, parent_model_dir=model_dir, fused=fused,
                         sequences=sequences if memory.state_dim == len(val_p.x[0]) else None,
                         log=lambda s: print_fn(f"finetune: {s}"))
        except (ExportError, CheckpointError, ManifestError) as exc:
            raise FinetuneError(f"export of the fine-tuned model failed: {exc}") from exc
        section = ("## Fine-tuning (mavrl finetune)\n\n"
                   f"Fine-tuned from `{parent.name}` on {train_p.n_flights} logged flight(s) "
                   f"({len(train_p.images)} policy ticks), evaluated on {val_p.n_flights} held-out flight(s); the VAE "
                   "(Eq. 1) and then the LSTM with its reconstruction head (Eq. 2, encoder frozen) were fine-tuned, the "
                   "policy was not touched.\n\n" + md + "\n| log | split | sha256 |\n|---|---|---|\n"
                   + "".join(f"| {r['file']} | {r['split']} | `{r['sha256']}` |\n" for r in records)
                   + "\nReconstructions: `finetune_reconstruction.png`.\n")
        _finish_model_folder(stage_model, record, section, figure)
        verify_model_dir(stage_model)
        check_out_dir(out_dir, model_dir, overwrite, inputs)   # again: the folder may have changed while training
        if out_dir.exists():
            old = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.old-"))
            os.rmdir(old)
            os.replace(out_dir, old)
            os.replace(stage_model, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(stage_model, out_dir)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    print_fn(f"finetune: wrote {out_dir} (manifest parent {parent.name}, {len(records)} logs by sha256, before/after "
             f"errors); figure {figure}")
    lines.append(f"finetune_minutes={minutes:.2f}")
    return FinetuneReport(out_dir, run_dir, before["table"], after["table"], int(len(targets)),
                          tuple(r["file"] for r in records if r["split"] == "train"),
                          tuple(r["file"] for r in records if r["split"] == "held-out"),
                          int(len(train_p.images)), int(len(val_p.images)), minutes, figure, tuple(lines))
