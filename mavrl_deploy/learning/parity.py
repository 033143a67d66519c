"""Parity between ONNX Runtime and torch over rendered depth sequences, the LSTM state carried."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from mavrl_deploy.learning.checkpoint import POLICY_PERIOD_S
from mavrl_deploy.learning.export_errors import ExportError, ExportParityError
from mavrl_deploy.learning.onnx_graphs import torch_reference_step

PARITY_TOLERANCE = 1e-4  # max |action_onnx - action_torch| after scaling to physical units
PARITY_STEPS = 200
PARITY_SEQUENCES = 2


def parity_sequences(n_sequences: int = PARITY_SEQUENCES, steps: int = PARITY_STEPS, seed: int = 0
                     ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rendered depth (steps, 256, 256) uint8 and x_t (steps, 7) float32 along flights through simulated forests.

    Each sequence is a forest (sim_bridge.world.generator.generate_world) flown from its start towards its goal at
    up to 3 m/s with a weaving yaw, imaged by the training camera through the training preprocessing
    (sim_bridge.env.render_depth_u8: stereo error model and invalid pixels included), so the networks see
    the inputs they fly on, and the LSTM state sweeps through a real 20 s history.
    """
    from mavrl_deploy.observation import compute_x_t_from_world_velocity
    from sim_bridge.env import render_depth_u8
    from sim_bridge.world.generator import generate_world

    out = []
    dt = float(POLICY_PERIOD_S)
    for i in range(n_sequences):
        world = generate_world(seed + i)
        start = np.asarray(world.start_enu_m, np.float64)
        goal = np.asarray(world.goal_enu_m, np.float64)
        bearing = math.atan2(goal[1] - start[1], goal[0] - start[0])
        t = np.arange(steps) * dt
        yaw = bearing + 0.4 * np.sin(2.0 * math.pi * t / 6.0)
        # Accelerate from hover over 2 s to a cruise that ends the sequence short of the goal (the camera keeps
        # seeing the forest), at most 3 m/s.
        d0 = float(np.hypot(*(goal - start)[:2]))
        cruise = min(3.0, 0.85 * d0 / max(steps * dt - 1.0, dt))
        speed = cruise * np.minimum(1.0, t / 2.0)
        heading = np.stack([np.cos(bearing), np.sin(bearing)])
        pos = start + np.concatenate([np.cumsum(speed * dt)[:, None] * heading[None, :],
                                      0.3 * np.sin(2.0 * math.pi * t / 9.0)[:, None]], axis=1)
        vel_world = np.concatenate([speed[:, None] * heading[None, :], np.gradient(pos[:, 2], dt)[:, None]], axis=1)
        x_t = compute_x_t_from_world_velocity(pos, vel_world, yaw, np.broadcast_to(goal, pos.shape)).astype(np.float32)
        depth = np.concatenate([render_depth_u8(world, pos[k:k + 50], yaw[k:k + 50], seed=seed + i, step=k)
                                for k in range(0, steps, 50)])
        out.append((np.ascontiguousarray(depth, dtype=np.uint8), x_t))
    return out


def measure_parity(tmp: Path, vae, memory, actor, act_max: tuple[float, ...], sequences, fused_present: bool) -> dict:
    """Run every sequence through torch and the runtime (split and, if present, fused), state carried; errors and times."""
    from mavrl_deploy.config import PolicyConfig
    from mavrl_deploy.policy import NonFiniteOutputError, OnnxPolicy, PolicyLoadError

    cfg = PolicyConfig(model_dir=str(tmp), providers=("CPUExecutionProvider",), intra_op_threads=1)
    paths = {}
    for key, fused in (("split", False), ("fused", True)) if fused_present else (("split", False),):
        try:
            paths[key] = OnnxPolicy.load(tmp, cfg, fused=fused)
        except PolicyLoadError as exc:
            if isinstance(exc.__cause__, NonFiniteOutputError):
                raise ExportParityError(f"export: the exported network's output is not finite on a neutral input "
                                        f"({exc.__cause__}); the checkpoint holds NaN/Inf weights") from exc
            raise ExportError(f"export: the runtime refuses the exported folder: {exc}") from exc
    return parity_loop(paths, vae, memory, actor, torch.tensor(act_max, dtype=torch.float32), sequences)


def parity_loop(paths: dict, vae, memory, actor, scale: torch.Tensor, sequences) -> dict:
    from mavrl_deploy.policy import NonFiniteOutputError

    errs = {k: 0.0 for k in paths}
    z_err = 0.0
    times: dict[str, list[float]] = {k: [] for k in paths}
    with torch.no_grad():
        for depth_seq, x_seq in sequences:
            for pol in paths.values():
                pol.reset()
            h, c = memory.initial_state(1)
            for t in range(len(depth_seq)):
                a_ref, z_ref, h, c = torch_reference_step(vae, memory, actor, scale, depth_seq[t], x_seq[t], h, c)
                a_ref, z_ref = a_ref.numpy(), z_ref.numpy()
                if not (np.isfinite(a_ref).all() and np.isfinite(z_ref).all()):
                    raise ExportParityError(f"export: the torch network's output is not finite at step {t}")
                for key, pol in paths.items():
                    t0 = time.perf_counter()
                    try:
                        out = pol.step(depth_seq[t], x_seq[t])
                    except NonFiniteOutputError as exc:
                        raise ExportParityError(f"export: ONNX Runtime output is not finite at step {t} ({exc})") from exc
                    times[key].append(time.perf_counter() - t0)
                    a = np.append(out.action.accel_heading_m_s2, out.action.yaw_rate_rad_s)
                    errs[key] = max(errs[key], float(np.abs(a - a_ref).max()))
                    z_err = max(z_err, float(np.abs(out.z_t - z_ref).max()))
    return {"errors": errs, "z_t_error": z_err,
            "p50_ms": {k: float(np.median(v) * 1e3) for k, v in times.items()},
            "steps": int(len(sequences[0][0])) if sequences else 0, "sequences": len(sequences)}
