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

import datetime as _dt
import os
import platform
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch

from mavrl_deploy import __version__ as MAVRL_VERSION
from mavrl_deploy.learning.checkpoint import CHECKPOINT_FILES, load_checkpoint
from mavrl_deploy.learning.export_errors import ExportError, ExportParityError
from mavrl_deploy.learning.folder_swap import swap_into_place
from mavrl_deploy.learning.model_card import EVAL_FILES_MD_JSON_CSV, write_model_card
from mavrl_deploy.learning.onnx_graphs import OPSET, export_graphs
from mavrl_deploy.learning.parity import PARITY_SEQUENCES, PARITY_STEPS, PARITY_TOLERANCE, measure_parity, parity_sequences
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

ACTION_NAMES = ("accel_forward_m_s2", "accel_left_m_s2", "accel_up_m_s2", "yaw_rate_rad_s")
ACTION_FRAME = ("heading frame (yaw-only FLU: x forward along the heading, y left, z up); yaw rate about world "
                "+z (ENU), counter-clockwise seen from above")
# Files of a checkpoint folder copied beside the weights: the evaluation learning.evaluate writes.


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
        roles = export_graphs(tmp, vae, memory, actor, act_max, contract, with_step=fused != "never")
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
        res = measure_parity(tmp, vae, memory, actor, act_max, sequences, "step" in roles)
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
