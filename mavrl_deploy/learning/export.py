"""Torch checkpoint -> verified ONNX model folder: the graphs, manifest.json, MODEL_CARD.md, the torch weights, and parity.

`export_model(checkpoint_dir, out_dir)` traces the checkpoint's VAE encoder, memory LSTM step, deterministic
actor and decoder (with the LSTM's reconstruction head) into ONNX at a fixed opset, checks each with
`onnx.checker`, and then proves the folder: it opens it through the flight runtime (mavrl_deploy.policy,
ONNX Runtime) and runs 200-step sequences of rendered depth (sim_bridge.camera, with the stereo error model)
through both ONNX Runtime and the torch modules with the LSTM state carried; the largest action difference
after scaling must be <= 1e-4 or nothing is written. The fused step.onnx is kept only if it measured faster
than the three graphs in that same run. The folder is built beside `out_dir` and renamed into place, so a
failed export leaves `out_dir` as it was.
"""

from __future__ import annotations

import copy
import datetime as _dt
import json
import math
import os
import platform
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mavrl_deploy import __version__ as MAVRL_VERSION
from mavrl_deploy.learning.checkpoint import CHECKPOINT_FILES, POLICY_PERIOD_S, load_checkpoint
from mavrl_deploy.learning.encoder_stem import space_to_depth_stem, stem_matches
from mavrl_deploy.learning.folder_swap import swap_into_place
from mavrl_deploy.learning.vae import IMAGE_SIZE_PX
from mavrl_deploy.manifest import (
    GRAPH_FILES,
    MANIFEST_FILE,
    RECON_TERM_NAMES,
    ActionSpec,
    Manifest,
    MemorySpec,
    config_sha256,
    graph_contract,
    hash_folder,
    read_manifest,
    sha256_file,
    write_manifest,
)

OPSET = 17  # run in full by ONNX Runtime >= 1.14 and TensorRT >= 8.5 (JetPack 5.1)
PARITY_TOLERANCE = 1e-4  # max |action_onnx - action_torch| after scaling to physical units
PARITY_STEPS = 200
PARITY_SEQUENCES = 2
ACTION_NAMES = ("accel_forward_m_s2", "accel_left_m_s2", "accel_up_m_s2", "yaw_rate_rad_s")
ACTION_FRAME = ("heading frame (yaw-only FLU: x forward along the heading, y left, z up); yaw rate about world "
                "+z (ENU), counter-clockwise seen from above")
# Files of a checkpoint folder copied beside the weights: the evaluation learning.evaluate writes.
EVAL_FILES_MD_JSON_CSV = ("eval.md", "eval.json", "eval.csv")


class ExportError(RuntimeError):
    """The export could not be completed (bad checkpoint, unusable output folder, failed checker)."""


class ExportParityError(ExportError):
    """ONNX Runtime and torch disagree by more than the tolerance: the model folder was not written."""


@dataclass(frozen=True)
class ExportReport:
    """What export_model did and measured."""

    out_dir: Path
    manifest: Manifest
    max_abs_action_error: float          # worst of the split and fused paths, physical units
    max_abs_z_t_error: float
    fused_kept: bool
    split_tick_ms_p50: float
    fused_tick_ms_p50: float | None


# --------------------------------------------------------------------------------------- export modules


class EncoderGraph(nn.Module):
    """depth_u8 (1,1,256,256) uint8 -> z_vae (1,64): the VAE mean of the image scaled to [0,1] as in training.

    The /255 is folded into the first convolution's weights (conv(x / 255, w) = conv(x, w / 255)): one
    elementwise pass over the 65,536 pixels less per tick. The first two convolutions are exported in the
    space-to-depth form of learning.encoder_stem, which ONNX Runtime's CPU kernels run faster. Both change the
    order of the sums only, a few float ulps that the parity check covers.
    """

    def __init__(self, vae: nn.Module):
        super().__init__()
        self.vae = copy.deepcopy(vae)
        scale = 1.0 / 255.0
        probe = torch.randint(0, 256, (1, 1, IMAGE_SIZE_PX, IMAGE_SIZE_PX),
                              generator=torch.Generator().manual_seed(0)).to(torch.float32)
        stem = space_to_depth_stem(self.vae.encoder, scale)
        # A stem the rewrite does not hold for is exported as it is (slower, never wrong).
        self.stem_rewritten = stem is not None and stem_matches(self.vae.encoder, stem, probe, scale)
        if not self.stem_rewritten:
            stem = copy.deepcopy(self.vae.encoder)
            first = next(m for m in stem if isinstance(m, nn.Conv2d))
            with torch.no_grad():
                first.weight.mul_(scale)
        self.convs = stem

    def forward(self, depth_u8: torch.Tensor) -> torch.Tensor:
        return self.vae.fc_mu(self.convs(depth_u8.to(torch.float32)).flatten(1))


class MemoryGraph(nn.Module):
    """One LSTM step with the state explicit: (z_vae, x_t, h, c) -> (z_t, h, c)."""

    def __init__(self, memory: nn.Module):
        super().__init__()
        self.memory = memory

    def forward(self, z_vae: torch.Tensor, x_t: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        return self.memory.step(z_vae, x_t, h, c)


class MemoryGraphNoState(nn.Module):
    """One LSTM step of a memory trained on z_vae only (state_dim = 0): (z_vae, h, c) -> (z_t, h, c)."""

    def __init__(self, memory: nn.Module):
        super().__init__()
        self.memory = memory

    def forward(self, z_vae: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        return self.memory.step(z_vae, None, h, c)


class PolicyGraph(nn.Module):
    """(z_t, x_t) -> (action = tanh(mean) * act_max, action_raw = tanh(mean)): the deterministic actor."""

    def __init__(self, actor: nn.Module, act_max: tuple[float, ...]):
        super().__init__()
        self.actor = actor
        self.register_buffer("act_max", torch.tensor(act_max, dtype=torch.float32).view(1, -1))

    def forward(self, z_t: torch.Tensor, x_t: torch.Tensor):
        raw = self.actor(torch.cat([z_t, x_t], dim=-1))
        return raw * self.act_max, raw


class DecoderGraph(nn.Module):
    """z_t (1,256) -> recon (1,3,256,256): recon head -> (past, current, future) latents -> shared VAE decoder."""

    def __init__(self, vae: nn.Module, memory: nn.Module):
        super().__init__()
        self.vae, self.memory = vae, memory

    def forward(self, z_t: torch.Tensor) -> torch.Tensor:
        lat = self.memory.reconstruct_latents(z_t)                  # (1, 3, z)
        img = self.vae.decode(lat.reshape(-1, lat.shape[-1]))       # (3, 1, H, W)
        return img.reshape(1, 3, img.shape[-2], img.shape[-1])


class StepGraph(nn.Module):
    """encoder + memory + policy in one graph: (depth_u8, x_t, h, c) -> (action, action_raw, z_t, z_vae, h, c)."""

    def __init__(self, vae: nn.Module, memory: nn.Module, actor: nn.Module, act_max: tuple[float, ...]):
        super().__init__()
        self.encoder = EncoderGraph(vae)
        self.memory = memory
        self.policy = PolicyGraph(actor, act_max)

    def forward(self, depth_u8: torch.Tensor, x_t: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        z_vae = self.encoder(depth_u8)
        z_t, h2, c2 = self.memory.step(z_vae, x_t if self.memory.state_dim > 0 else None, h, c)
        action, raw = self.policy(z_t, x_t)
        return action, raw, z_t, z_vae, h2, c2


def torch_reference_step(vae: nn.Module, memory: nn.Module, actor: nn.Module, act_max: torch.Tensor,
                         depth_u8: np.ndarray, x_t: np.ndarray, h: torch.Tensor, c: torch.Tensor):
    """One tick through the torch modules themselves (what parity compares against, and the bench's baseline).

    Returns (action (4,), z_t (256,), h, c) as torch tensors.
    """
    img = torch.from_numpy(depth_u8).reshape(1, 1, *depth_u8.shape).to(torch.float32) / 255.0
    x = torch.from_numpy(np.asarray(x_t, np.float32)).reshape(1, -1)
    z_vae = vae.encode(img)[0]
    z_t, h, c = memory.step(z_vae, x if memory.state_dim > 0 else None, h, c)
    action = actor(torch.cat([z_t, x], dim=-1)) * act_max
    return action[0], z_t[0], h, c


# --------------------------------------------------------------------------------------- parity input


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


# --------------------------------------------------------------------------------------- export steps


def export_graph(module: nn.Module, args: tuple, path: Path, input_names: list[str], output_names: list[str]) -> None:
    """Trace `module` on `args` to ONNX at OPSET (static shapes) and run onnx.checker on the file; ExportError if it fails."""
    import onnx

    module.eval()
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript exporter is the one that needs no extra package (the dynamo one needs onnxscript);
        # it warns that it is deprecated. The graphs are small, static and checked below.
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET, input_names=input_names,
                          output_names=output_names, do_constant_folding=True, export_params=True)
    model = onnx.load(str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"{path.name}: onnx.checker rejects the exported graph: {exc}") from exc
    if model.opset_import[0].version != OPSET:
        raise ExportError(f"{path.name}: exported at opset {model.opset_import[0].version}, expected {OPSET}")


def _zeros_like_spec(spec) -> torch.Tensor:
    dtype = torch.uint8 if spec.dtype == "uint8" else torch.float32
    if dtype == torch.uint8:
        return torch.full(spec.shape, 128, dtype=dtype)
    return torch.zeros(spec.shape, dtype=dtype)


def _export_graphs(tmp: Path, vae, memory, actor, act_max: tuple[float, ...], contract: dict, with_step: bool) -> list[str]:
    def args_of(role: str) -> tuple:
        return tuple(_zeros_like_spec(t) for t in contract[role].inputs)

    def names(role: str, kind: str) -> list[str]:
        return [t.name for t in getattr(contract[role], kind)]

    mem_module = MemoryGraph(memory) if memory.state_dim > 0 else MemoryGraphNoState(memory)
    modules = {"encoder": EncoderGraph(vae), "memory": mem_module, "policy": PolicyGraph(actor, act_max),
               "decoder": DecoderGraph(vae, memory)}
    if with_step:
        modules["step"] = StepGraph(vae, memory, actor, act_max)
    for role, module in modules.items():
        export_graph(module, args_of(role), tmp / GRAPH_FILES[role], names(role, "inputs"), names(role, "outputs"))
    return list(modules)


def _versions() -> dict[str, str]:
    import onnx
    import onnxruntime

    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
            "mavrl": MAVRL_VERSION, "python": platform.python_version()}


def _depth_preprocessing(cfg: dict) -> tuple[dict, str]:
    """The depth.DepthPreprocessSpec the model was trained with (the checkpoint's record when it is one), and its source."""
    from mavrl_deploy.depth import DEFAULT_SPEC, DepthPreprocessSpec

    try:
        return DepthPreprocessSpec.from_dict(cfg.get("depth_preprocessing")).to_dict(), "checkpoint config.json"
    except ValueError:
        return DEFAULT_SPEC.to_dict(), ("mavrl_deploy.depth defaults: the checkpoint's depth_preprocessing is not a "
                                        "DepthPreprocessSpec record")


def _parent_model(parent_dir: str | Path | None, cfg: dict) -> dict | None:
    if parent_dir is not None:
        pm = read_manifest(parent_dir)
        return {"name": pm.name, "path": str(Path(parent_dir)),
                "manifest_sha256": sha256_file(Path(parent_dir) / MANIFEST_FILE),
                "training_config_sha256": pm.training_config_sha256}
    parent = cfg.get("parent_model")
    return dict(parent) if isinstance(parent, dict) else None


def _build_manifest(name: str, tmp: Path, cfg: dict, memory, act_max: tuple[float, ...], contract: dict,
                    roles: list[str], parity: dict, parent: dict | None, extra: dict) -> Manifest:
    mem = MemorySpec(z_dim=memory.z_dim, state_dim=memory.state_dim, hidden_dim=memory.hidden_dim,
                     horizon_steps=memory.horizon_steps, recon_terms=tuple(memory.recon_terms))
    x_t = dict(cfg.get("x_t", {}))
    x_t.setdefault("fields", [])
    enc_in = contract["encoder"].inputs[0]
    return Manifest(
        name=name,
        created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        opset=OPSET,
        files=hash_folder(tmp),
        graphs={r: contract[r] for r in roles},
        encoder_input={
            "tensor": enc_in.name, "dtype": enc_in.dtype, "shape": list(enc_in.shape),
            "values": "mavrl_deploy.depth.preprocess_depth output unchanged: 0..255 for 0..clip_max_m",
            "in_graph": "float(depth_u8) / 255 -> VAE encoder -> mean (no sampling)",
            "why": "the runtime passes depth.py's uint8 image as is (no per-tick conversion, 4x fewer bytes), "
                   "and the /255 training used cannot be forgotten or doubled outside the graph",
        },
        depth_preprocessing=_depth_preprocessing(cfg)[0],
        action=ActionSpec(tuple(float(a) for a in act_max), ACTION_NAMES, ACTION_FRAME),
        policy_period_s=float(cfg.get("policy_period_s", 0.1)),
        memory=mem,
        x_t=x_t,
        decoder={
            "input": "z_t (1,256): the memory latent a policy step returns",
            "graph": "memory.recon_head (hidden -> 3 x z) then the VAE decoder, shared by the three images",
            "output": "recon (1,3,256,256) float32 in [0,1]; channel 0 = past t-T, 1 = current t, 2 = future t+T",
            "horizon_steps": mem.horizon_steps,
            "trained_terms": dict(zip(RECON_TERM_NAMES, mem.recon_terms, strict=True)),
        },
        training_config=cfg,
        training_config_sha256=config_sha256(cfg),
        versions=_versions(),
        parent_model=parent,
        parity=parity,
        extra=extra,
    )


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (dict, list)):
        return "`" + json.dumps(v, sort_keys=True) + "`"
    return str(v)


def _eval_section(checkpoint_dir: Path) -> list[str]:
    """The checkpoint's evaluation (learning.evaluate writes eval.md and eval.json beside it), as Markdown."""
    lines = ["## Measured success rates", ""]
    # learning.pipeline.publish puts eval.md / eval.json beside the torch/ folder it fills, so look there too.
    where = next((d for d in (checkpoint_dir, checkpoint_dir.parent)
                  if any((d / f).is_file() for f in EVAL_FILES_MD_JSON_CSV)), checkpoint_dir)
    md, js, csv = (where / f for f in EVAL_FILES_MD_JSON_CSV)
    if md.is_file():
        return lines + [f"From `{md.name}` of the checkpoint:", "", md.read_text(encoding="utf-8").strip(), ""]
    if js.is_file():
        data = json.loads(js.read_text(encoding="utf-8"))
        groups = data.get("groups") if isinstance(data, dict) else None
        if isinstance(groups, dict) and groups:
            keys = list(dict.fromkeys(k for g in groups.values() if isinstance(g, dict) for k in g))
            lines += [f"From `{js.name}` of the checkpoint:", "", "| group | " + " | ".join(keys) + " |",
                      "|---|" + "---|" * len(keys)]
            lines += ["| " + name + " | " + " | ".join(_fmt_value(g.get(k, "")) for k in keys) + " |"
                      for name, g in groups.items() if isinstance(g, dict)]
            return lines + [""]
    if csv.is_file():
        rows = [[c.strip() for c in r.split(",")] for r in csv.read_text(encoding="utf-8").strip().splitlines() if r.strip()]
        if rows:
            lines += [f"From `{csv.name}` of the checkpoint:", "", "| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
            return lines + ["| " + " | ".join(r) + " |" for r in rows[1:]] + [""]
    return lines + ["No evaluation table in the checkpoint folder: this model's success rates were not measured.", ""]


def write_model_card(path: Path, manifest: Manifest, checkpoint_dir: Path) -> None:
    """MODEL_CARD.md from the checkpoint's config, its evaluation table (if any) and the export's parity."""
    cfg = manifest.training_config
    training = cfg.get("training", {})
    is_random = isinstance(training, dict) and training.get("kind") == "random"
    net = cfg.get("network", {})
    terms = ", ".join(f"{n} {'on' if t else 'off'}" for n, t in zip(RECON_TERM_NAMES, manifest.memory.recon_terms, strict=True))
    lines = [f"# Model card: {manifest.name}", ""]
    if is_random:
        lines += ["**Random weights** (a seeded, untrained checkpoint): for tests and benchmarks only. It does not fly.", ""]
    lines += [
        "MAVRL obstacle avoidance (paper §III): a VAE encodes each 256x256 depth image to 64 numbers, a single-layer "
        f"LSTM ({manifest.memory.hidden_dim} hidden) turns the sequence and the state x_t into the memory latent z_t, "
        "and a deterministic PPO actor maps [z_t, x_t] to a heading-frame acceleration and yaw rate.",
        "",
        "## What it was trained on",
        "",
        "| key | value |",
        "|---|---|",
    ]
    items = training.items() if isinstance(training, dict) else [("training", training)]
    lines += [f"| {k} | {_fmt_value(v)} |" for k, v in items] or ["| (none recorded) | |"]
    lines += [
        "",
        f"Network: {_fmt_value(net)}. Memory horizon T = {manifest.memory.horizon_steps} policy steps "
        f"({manifest.memory.horizon_steps * manifest.policy_period_s:g} s at {manifest.policy_period_s:g} s per step); "
        f"reconstruction terms (Eq. 2): {terms}. State vector: {manifest.x_t.get('version', 'unversioned')}.",
        f"Training config sha256: `{manifest.training_config_sha256}`.",
        "",
    ]
    lines += _eval_section(checkpoint_dir)
    p = manifest.parity
    lines += [
        "## Export check",
        "",
        f"ONNX opset {manifest.opset}. torch vs ONNX Runtime over {p.get('sequences')} sequences ({p.get('source')}) of "
        f"{p.get('steps')} steps with the LSTM state carried: max |action error| = {p.get('max_abs_action_error', 0):.2e} "
        f"(tolerance {p.get('tolerance')}), max |z_t error| = {p.get('max_abs_z_t_error', 0):.2e}.",
        "",
        "## Known limits",
        "",
        "- Trained in simulation with yaw-only kinematics (paper Eq. 3): the training camera is always level, while a "
        "real drone pitches about 22 degrees at 4 m/s^2 (see `policy.gravity_align`).",
        "- Depth comes from a simulated camera with a stereo-like error model; real D435i noise, holes and filtering differ.",
        "- Reconstructions of the future (t+T) are the least accurate (paper Fig. 2b); a term trained off is not meaningful.",
        f"- Actions are tanh-bounded to act_max = {list(manifest.action.scale)} (m/s^2, m/s^2, m/s^2, rad/s); the MPC "
        "and the safety limits bound what the drone does with them.",
        "- Trained with a policy step of "
        f"{manifest.policy_period_s:g} s: running it at another rate changes what the memory horizon means.",
        "",
    ]
    if manifest.parent_model:
        lines += [f"Fine-tuned from `{manifest.parent_model.get('name')}` "
                  f"(manifest sha256 `{manifest.parent_model.get('manifest_sha256', '?')}`).", ""]
    path.write_text("\n".join(lines), encoding="utf-8")


def _measure_parity(tmp: Path, vae, memory, actor, act_max: tuple[float, ...], sequences, fused_present: bool) -> dict:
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
    return _parity_loop(paths, vae, memory, actor, torch.tensor(act_max, dtype=torch.float32), sequences)


def _parity_loop(paths: dict, vae, memory, actor, scale: torch.Tensor, sequences) -> dict:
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


def _prepare_out(out: Path, checkpoint_dir: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise ExportError(f"{out}: exists and is not a folder")
    contents = [p for p in out.iterdir()]
    holds_checkpoint = checkpoint_dir.resolve().is_relative_to(out.resolve())
    if contents and not (overwrite or (out / MANIFEST_FILE).is_file() or holds_checkpoint):
        raise ExportError(f"{out}: exists, is not empty and is not a model folder (no {MANIFEST_FILE}); "
                          "choose another --out or pass --overwrite")


def _carry_extras(out: Path, tmp: Path) -> list[str]:
    """Copy the files of an existing out folder that export does not write (training curves, eval tables) into tmp.

    They are hashed into the new manifest like every other file. The graphs, manifest, card and torch/ are
    always written afresh (torch/ from --checkpoint).
    """
    if not out.is_dir():
        return []
    ours = set(GRAPH_FILES.values()) | {MANIFEST_FILE, "MODEL_CARD.md", "torch"}
    kept = []
    for p in sorted(out.iterdir()):
        if p.name in ours or p.name.startswith("."):
            continue
        if p.is_dir():
            shutil.copytree(p, tmp / p.name, symlinks=False)
        elif p.is_file():
            shutil.copy2(p, tmp / p.name)
        else:
            continue
        kept.append(p.name)
    return kept


def _finalise_permissions(root: Path) -> None:
    # The runtime refuses a model others can write (manifest.verify_model_dir), whatever the umask was.
    for dirpath, _dirnames, filenames in os.walk(root):
        os.chmod(dirpath, 0o755)
        for f in filenames:
            os.chmod(os.path.join(dirpath, f), 0o644)


def export_model(checkpoint_dir: str | Path, out_dir: str | Path, *, name: str | None = None,
                 parent_model_dir: str | Path | None = None, fused: str = "auto", sequences: list | None = None,
                 n_sequences: int = PARITY_SEQUENCES, steps: int = PARITY_STEPS, seed: int = 0,
                 tolerance: float = PARITY_TOLERANCE, overwrite: bool = False, log=print) -> ExportReport:
    """Export a checkpoint folder (learning.checkpoint layout) to a verified model folder at out_dir.

    fused: "auto" keeps step.onnx only if it measured faster than the three graphs, "always"/"never" force it.
    sequences: parity input as [(depth_u8 (L,256,256), x_t (L,7)), ...]; default: rendered by sim_bridge.
    Raises ExportParityError (out_dir untouched) when any action differs by more than `tolerance`.
    """
    if fused not in ("auto", "always", "never"):
        raise ExportError(f"export: fused must be auto, always or never; got {fused!r}")
    threads = torch.get_num_threads()
    # One torch thread throughout (tracing and the parity reference): on a loaded machine more only contend.
    torch.set_num_threads(1)
    try:
        # Absolute: the parity check loads the result with OnnxPolicy, whose relative paths are the package's.
        return _export(Path(checkpoint_dir), Path(out_dir).absolute(), name, parent_model_dir, fused, sequences,
                       n_sequences, steps, seed, tolerance, overwrite, log)
    finally:
        torch.set_num_threads(threads)


def _export(checkpoint_dir: Path, out: Path, name, parent_model_dir, fused: str, sequences, n_sequences: int, steps: int,
            seed: int, tolerance: float, overwrite: bool, log) -> ExportReport:
    _prepare_out(out, checkpoint_dir, overwrite)
    vae, memory, actor, cfg = load_checkpoint(checkpoint_dir)
    act_max = tuple(float(a) for a in cfg.get("act_max", ()))
    if len(act_max) != actor.act_dim:
        raise ExportError(f"{checkpoint_dir / 'config.json'}: act_max {list(act_max)} does not have {actor.act_dim} values")
    x_dim = actor.obs_dim - memory.hidden_dim
    contract = graph_contract(memory.z_dim, memory.state_dim, memory.hidden_dim, x_dim=x_dim, act_dim=actor.act_dim)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.export-"))
    try:
        log(f"export: tracing {checkpoint_dir} at opset {OPSET}")
        roles = _export_graphs(tmp, vae, memory, actor, act_max, contract, with_step=fused != "never")
        (tmp / "torch").mkdir()
        for f in CHECKPOINT_FILES + EVAL_FILES_MD_JSON_CSV:
            if (checkpoint_dir / f).is_file():
                shutil.copy2(checkpoint_dir / f, tmp / "torch" / f)
        carried = _carry_extras(out, tmp)
        if carried:
            log(f"export: kept {', '.join(carried)} from the previous {out}")
        parent = _parent_model(parent_model_dir, cfg)
        name = name or out.name
        # A first manifest so the runtime can open the folder for the parity run; rewritten below with the results.
        write_manifest(tmp, _build_manifest(name, tmp, cfg, memory, act_max, contract, roles, {}, parent, {}))
        _finalise_permissions(tmp)
        source = "caller-supplied sequences"
        if sequences is None:
            source = "sim_bridge.camera rendered depth along simulated flights"
            log(f"export: rendering {n_sequences} depth sequences of {steps} steps for the parity check")
            sequences = parity_sequences(n_sequences, steps, seed)
        log("export: parity torch vs ONNX Runtime (LSTM state carried)")
        res = _measure_parity(tmp, vae, memory, actor, act_max, sequences, "step" in roles)
        worst = max(res["errors"].values())
        for key, err in res["errors"].items():
            log(f"export: parity {key}: max |action error| = {err:.3e} (tolerance {tolerance:g}), "
                f"p50 {res['p50_ms'][key]:.3f} ms/tick")
        if not worst <= tolerance:
            raise ExportParityError(f"export: ONNX Runtime and torch differ by {worst:.3e} in the action (physical units), "
                                    f"above the tolerance {tolerance:g}; {out} was not written")
        fused_ms = res["p50_ms"].get("fused")
        keep_fused = "step" in roles and (fused == "always" or fused_ms < res["p50_ms"]["split"])
        if "step" in roles and not keep_fused:
            (tmp / GRAPH_FILES["step"]).unlink()
            roles.remove("step")
        log(f"export: fused step.onnx {'kept' if keep_fused else 'dropped'}"
            + (f" (fused {fused_ms:.3f} ms vs split {res['p50_ms']['split']:.3f} ms p50)" if fused_ms is not None else ""))
        parity = {"tolerance": tolerance, "sequences": res["sequences"], "steps": res["steps"],
                  "source": source,
                  "max_abs_action_error": worst, "max_abs_action_error_by_path": res["errors"],
                  "max_abs_z_t_error": res["z_t_error"], "providers": ["CPUExecutionProvider"]}
        extra = {"depth_preprocessing_source": _depth_preprocessing(cfg)[1],
                 "fused_step": {"kept": keep_fused, "split_tick_ms_p50": res["p50_ms"]["split"],
                                "fused_tick_ms_p50": fused_ms, "measured": "during the parity run, 1 thread, CPU"}}
        draft = _build_manifest(name, tmp, cfg, memory, act_max, contract, roles, parity, parent, extra)
        write_model_card(tmp / "MODEL_CARD.md", draft, checkpoint_dir)
        manifest = _build_manifest(name, tmp, cfg, memory, act_max, contract, roles, parity, parent, extra)
        write_manifest(tmp, manifest)
        _finalise_permissions(tmp)
        swap_into_place(tmp, out)
        log(f"export: wrote {out} ({', '.join(GRAPH_FILES[r] for r in roles)}, manifest.json, MODEL_CARD.md, torch/)")
        return ExportReport(out, manifest, worst, res["z_t_error"], keep_fused, res["p50_ms"]["split"], fused_ms)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
