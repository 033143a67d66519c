"""The model folder's manifest.json: what every file is (sha256), what every graph takes and returns, and how to feed it.

A model folder (models/NAME/) holds encoder.onnx, memory.onnx, policy.onnx, decoder.onnx, optionally the fused
step.onnx, MODEL_CARD.md, the torch weights it came from (torch/), and manifest.json, written last by
`mavrl export`. This module reads, writes and verifies it with the standard library only: the flight
daemon calls `verify_model_dir` before it opens a single ONNX session, and it never imports torch.

Verification refuses, with a ManifestError naming the folder, the file and what was expected: a missing
or malformed manifest, a listed file that is missing or whose sha256 differs, a path or symlink that
leaves the folder, and a folder or file that other users may write to (world-writable, or owned by a
user other than you or root), since whoever can write the model can steer the drone.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "mavrl-model/1"
# Graph roles a model folder may carry; the first three are what one policy tick needs.
REQUIRED_GRAPHS = ("encoder", "memory", "policy")
OPTIONAL_GRAPHS = ("decoder", "step")
GRAPH_FILES = {"encoder": "encoder.onnx", "memory": "memory.onnx", "policy": "policy.onnx",
               "decoder": "decoder.onnx", "step": "step.onnx"}
DTYPES = ("float32", "uint8", "int64")
RECON_TERM_NAMES = ("past", "current", "future")


class ManifestError(ValueError):
    """A model folder or its manifest.json is missing, malformed, tampered with or unsafe to load."""


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: ONNX name, static shape, numpy dtype name."""

    name: str
    shape: tuple[int, ...]
    dtype: str

    def to_dict(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class GraphSpec:
    """One ONNX file of the folder and its I/O, in the order the graph declares them."""

    file: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def input(self, name: str) -> TensorSpec:
        for t in self.inputs:
            if t.name == name:
                return t
        raise KeyError(name)

    def output(self, name: str) -> TensorSpec:
        for t in self.outputs:
            if t.name == name:
                return t
        raise KeyError(name)

    def to_dict(self) -> dict:
        return {"file": self.file, "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs]}


@dataclass(frozen=True)
class ActionSpec:
    """How the policy's tanh output maps to the physical command."""

    scale: tuple[float, ...]        # act_max: action = tanh(mean) * scale, applied inside policy.onnx
    names: tuple[str, ...]          # e.g. accel_forward_m_s2, ..., yaw_rate_rad_s
    frame: str                      # the frame the acceleration is in (heading frame, yaw-only FLU)


@dataclass(frozen=True)
class MemorySpec:
    """The LSTM memory: sizes, horizon T (policy steps) and which images Eq. 2 reconstructed."""

    z_dim: int
    state_dim: int
    hidden_dim: int
    horizon_steps: int
    recon_terms: tuple[bool, bool, bool]   # (past t-T, current t, future t+T)


@dataclass(frozen=True)
class Manifest:
    """manifest.json as a typed record (see `Manifest.to_dict` for the file layout)."""

    name: str
    created_utc: str
    opset: int
    files: dict[str, str]                   # relative posix path -> sha256 hex, every file but manifest.json
    graphs: dict[str, GraphSpec]            # role -> graph
    encoder_input: dict[str, Any]           # how the depth image enters encoder.onnx (dtype, scaling)
    depth_preprocessing: dict[str, Any]     # mavrl_deploy.depth.DepthPreprocessSpec.to_dict()
    action: ActionSpec
    policy_period_s: float
    memory: MemorySpec
    x_t: dict[str, Any]                     # the state vector's definition: observation.XT_VERSION and fields
    decoder: dict[str, Any]                 # what decoder.onnx reconstructs, and from what
    training_config: dict[str, Any]
    training_config_sha256: str
    versions: dict[str, str]                # torch, onnx, onnxruntime, mavrl used for the export
    parent_model: dict[str, Any] | None     # the model a fine-tuned one started from (name, manifest sha256)
    parity: dict[str, Any]                  # the export's own torch vs ONNX Runtime check
    extra: dict[str, Any] = field(default_factory=dict)  # anything else (e.g. fused-step timings)
    format: str = MANIFEST_FORMAT

    def to_dict(self) -> dict:
        return {
            "format": self.format,
            "name": self.name,
            "created_utc": self.created_utc,
            "opset": self.opset,
            "files": dict(sorted(self.files.items())),
            "graphs": {k: g.to_dict() for k, g in self.graphs.items()},
            "encoder_input": self.encoder_input,
            "depth_preprocessing": self.depth_preprocessing,
            "action": {"scale": list(self.action.scale), "names": list(self.action.names), "frame": self.action.frame},
            "policy_period_s": self.policy_period_s,
            "memory": {"z_dim": self.memory.z_dim, "state_dim": self.memory.state_dim,
                       "hidden_dim": self.memory.hidden_dim, "horizon_steps": self.memory.horizon_steps,
                       "recon_terms": dict(zip(RECON_TERM_NAMES, self.memory.recon_terms, strict=True))},
            "x_t": self.x_t,
            "decoder": self.decoder,
            "training_config": self.training_config,
            "training_config_sha256": self.training_config_sha256,
            "versions": self.versions,
            "parent_model": self.parent_model,
            "parity": self.parity,
            "extra": self.extra,
        }


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the bytes a config hash is taken over."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def config_sha256(config: dict) -> str:
    """sha256 of the canonical JSON of a training config (so two runs with the same config share a hash)."""
    return hashlib.sha256(canonical_json(config).encode("ascii")).hexdigest()


def hash_folder(model_dir: str | Path) -> dict[str, str]:
    """sha256 of every regular file under model_dir except manifest.json, keyed by relative posix path."""
    root = Path(model_dir)
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.relative_to(root).as_posix() != MANIFEST_FILE:
            out[p.relative_to(root).as_posix()] = sha256_file(p)
    return out


def write_manifest(model_dir: str | Path, manifest: Manifest) -> Path:
    """Write manifest.json (mode 0644) into model_dir; its `files` must already hold every file's hash."""
    path = Path(model_dir) / MANIFEST_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest.to_dict(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------- reading


def _need(table: dict, key: str, typ: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(table, dict) or key not in table:
        raise ManifestError(f"{where}: missing field {key!r}")
    value = table[key]
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, typ) or (isinstance(value, bool) and typ in (int, float)):
        raise ManifestError(f"{where}: field {key!r} = {value!r} is not {getattr(typ, '__name__', typ)}")
    return value


def _tensor(d: Any, where: str) -> TensorSpec:
    if not isinstance(d, dict):
        raise ManifestError(f"{where}: expected an object with name, shape, dtype; got {d!r}")
    name = _need(d, "name", str, where)
    shape = _need(d, "shape", list, where)
    if not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape):
        raise ManifestError(f"{where}: {name}: shape {shape!r} must be positive integers (static shapes only)")
    dtype = _need(d, "dtype", str, where)
    if dtype not in DTYPES:
        raise ManifestError(f"{where}: {name}: dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    return TensorSpec(name, tuple(shape), dtype)


def _graph(role: str, d: Any, where: str) -> GraphSpec:
    w = f"{where}: graphs.{role}"
    file = _need(d, "file", str, w)
    ins = tuple(_tensor(t, f"{w}.inputs[{i}]") for i, t in enumerate(_need(d, "inputs", list, w)))
    outs = tuple(_tensor(t, f"{w}.outputs[{i}]") for i, t in enumerate(_need(d, "outputs", list, w)))
    if not ins or not outs:
        raise ManifestError(f"{w}: a graph needs at least one input and one output")
    return GraphSpec(file, ins, outs)


def manifest_from_dict(d: Any, where: str = MANIFEST_FILE) -> Manifest:
    """Validate a parsed manifest.json; raises ManifestError naming the field."""
    if not isinstance(d, dict):
        raise ManifestError(f"{where}: expected a JSON object at the top level")
    fmt = _need(d, "format", str, where)
    if fmt != MANIFEST_FORMAT:
        raise ManifestError(f"{where}: format {fmt!r} is not {MANIFEST_FORMAT!r} (re-export the model with this mavrl)")
    files = _need(d, "files", dict, where)
    for k, v in files.items():
        if not (isinstance(v, str) and len(v) == 64 and all(ch in "0123456789abcdef" for ch in v)):
            raise ManifestError(f"{where}: files[{k!r}] = {v!r} is not a sha256 hex digest")
    graphs_d = _need(d, "graphs", dict, where)
    unknown = sorted(set(graphs_d) - set(REQUIRED_GRAPHS) - set(OPTIONAL_GRAPHS))
    if unknown:
        raise ManifestError(f"{where}: unknown graph {unknown[0]!r}; expected "
                            + ", ".join(REQUIRED_GRAPHS + OPTIONAL_GRAPHS))
    for role in REQUIRED_GRAPHS:
        if role not in graphs_d:
            raise ManifestError(f"{where}: graphs.{role} is missing; a policy tick needs {', '.join(REQUIRED_GRAPHS)}")
    graphs = {role: _graph(role, g, where) for role, g in graphs_d.items()}
    for role, g in graphs.items():
        if g.file not in files:
            raise ManifestError(f"{where}: graphs.{role}.file {g.file!r} has no sha256 in files")
    act = _need(d, "action", dict, where)
    scale = _need(act, "scale", list, f"{where}: action")
    names = _need(act, "names", list, f"{where}: action")
    if len(scale) != 4 or len(names) != 4 or not all(isinstance(s, (int, float)) and s > 0 for s in scale):
        raise ManifestError(f"{where}: action.scale must be 4 positive numbers and action.names 4 names; "
                            f"got {scale!r}, {names!r}")
    mem = _need(d, "memory", dict, where)
    wm = f"{where}: memory"
    terms = _need(mem, "recon_terms", dict, wm)
    if set(terms) != set(RECON_TERM_NAMES) or not all(isinstance(v, bool) for v in terms.values()):
        raise ManifestError(f"{wm}: recon_terms must map {', '.join(RECON_TERM_NAMES)} to booleans; got {terms!r}")
    period = _need(d, "policy_period_s", float, where)
    if not 0.0 < period <= 1.0:
        raise ManifestError(f"{where}: policy_period_s = {period} is out of range; expected (0, 1]")
    parent = d.get("parent_model")
    if parent is not None and not isinstance(parent, dict):
        raise ManifestError(f"{where}: parent_model must be null or an object; got {parent!r}")
    return Manifest(
        name=_need(d, "name", str, where),
        created_utc=_need(d, "created_utc", str, where),
        opset=_need(d, "opset", int, where),
        files=dict(files),
        graphs=graphs,
        encoder_input=_need(d, "encoder_input", dict, where),
        depth_preprocessing=_need(d, "depth_preprocessing", dict, where),
        action=ActionSpec(tuple(float(s) for s in scale), tuple(str(n) for n in names),
                          _need(act, "frame", str, f"{where}: action")),
        policy_period_s=period,
        memory=MemorySpec(z_dim=_need(mem, "z_dim", int, wm), state_dim=_need(mem, "state_dim", int, wm),
                          hidden_dim=_need(mem, "hidden_dim", int, wm), horizon_steps=_need(mem, "horizon_steps", int, wm),
                          recon_terms=tuple(terms[n] for n in RECON_TERM_NAMES)),
        x_t=_need(d, "x_t", dict, where),
        decoder=_need(d, "decoder", dict, where),
        training_config=_need(d, "training_config", dict, where),
        training_config_sha256=_need(d, "training_config_sha256", str, where),
        versions=_need(d, "versions", dict, where),
        parent_model=parent,
        parity=_need(d, "parity", dict, where),
        extra=d.get("extra", {}) if isinstance(d.get("extra", {}), dict) else {},
        format=fmt,
    )


def read_manifest(model_dir: str | Path) -> Manifest:
    """Parse and validate model_dir/manifest.json (no file hashing; see verify_model_dir)."""
    path = Path(model_dir) / MANIFEST_FILE
    if not Path(model_dir).is_dir():
        raise ManifestError(f"{model_dir}: model folder does not exist (expected a folder written by `mavrl export`)")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError(f"{path}: missing; {model_dir} is not a model folder written by `mavrl export`") from None
    except OSError as exc:
        raise ManifestError(f"{path}: cannot read: {exc.strerror}") from exc
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON: {exc}") from exc
    m = manifest_from_dict(d, str(path))
    expected = config_sha256(m.training_config)
    if m.training_config_sha256 != expected:
        raise ManifestError(f"{path}: training_config_sha256 {m.training_config_sha256} does not match the "
                            f"training_config it holds ({expected}); the manifest was edited")
    return m


# ------------------------------------------------------------------------------------------ verification


def _check_not_writable_by_others(path: Path, st: os.stat_result, what: str) -> None:
    if st.st_mode & stat.S_IWOTH:
        raise ManifestError(f"{path}: {what} is writable by every user (mode {stat.S_IMODE(st.st_mode):04o}); "
                            f"run `chmod o-w {path}` (whoever can write the model can steer the drone)")
    if st.st_mode & stat.S_IWGRP:
        raise ManifestError(f"{path}: {what} is writable by its group (gid {st.st_gid}, mode "
                            f"{stat.S_IMODE(st.st_mode):04o}); run `chmod -R g-w` on the model folder (whoever can "
                            "write the model can steer the drone)")
    if hasattr(os, "getuid") and st.st_uid not in (0, os.getuid()):
        raise ManifestError(f"{path}: {what} is owned by uid {st.st_uid}, not by you (uid {os.getuid()}) or root; "
                            f"refusing a model another user can rewrite")


def _safe_member(root: Path, rel: str, where: str) -> Path:
    pure = PurePosixPath(rel)
    if pure.is_absolute() or ".." in pure.parts or not pure.parts or "\\" in rel:
        raise ManifestError(f"{where}: files entry {rel!r} is not a relative path inside the model folder")
    p = root.joinpath(*pure.parts)
    resolved = p.resolve()
    if not resolved.is_relative_to(root):
        raise ManifestError(f"{p}: resolves to {resolved}, outside the model folder {root} (a symlink escapes it)")
    return p


def verify_model_dir(model_dir: str | Path, check_hashes: bool = True) -> Manifest:
    """Read manifest.json and check the folder is complete, untampered and not writable by others.

    Returns the Manifest; raises ManifestError naming the first problem found. Symlinks inside the
    folder that stay inside it are allowed; the folder path itself may be a symlink.
    """
    root = Path(model_dir).resolve()
    where = str(root / MANIFEST_FILE)
    _safe_member(root, MANIFEST_FILE, where)     # the manifest decides how depth feeds the net: never read from elsewhere
    m = read_manifest(root)
    _check_not_writable_by_others(root, root.stat(), "model folder")
    _check_not_writable_by_others(root / MANIFEST_FILE, (root / MANIFEST_FILE).stat(), "manifest")
    checked_dirs = {root}
    for rel, digest in sorted(m.files.items()):
        p = _safe_member(root, rel, where)
        if not p.exists():
            raise ManifestError(f"{p}: missing (listed in {where} with sha256 {digest[:12]}...)")
        if not p.is_file():
            raise ManifestError(f"{p}: not a regular file (listed in {where})")
        for parent in p.resolve().parents:
            if parent == root or not parent.is_relative_to(root):
                break
            if parent not in checked_dirs:
                _check_not_writable_by_others(parent, parent.stat(), "model sub-folder")
                checked_dirs.add(parent)
        _check_not_writable_by_others(p, p.stat(), "model file")
        if check_hashes:
            actual = sha256_file(p)
            if actual != digest:
                raise ManifestError(f"{p}: sha256 {actual} does not match {digest} in {where}; "
                                    f"the file was changed after export (re-export or restore it)")
    return m


# ------------------------------------------------------------------------------------------ graph contract


def graph_contract(z_dim: int, memory_state_dim: int, hidden_dim: int, x_dim: int = 7, image_px: int = 256,
                   act_dim: int = 4) -> dict[str, GraphSpec]:
    """The I/O every graph role must have (batch 1, static shapes): what export writes and policy.py feeds.

    encoder: depth_u8 (1,1,H,W) uint8, the preprocessed image itself (the graph divides by 255) -> z_vae (1,z)
      = the VAE mean (deterministic: no sampling at run time).
    memory:  z_vae, [x_t (1,x) unless the LSTM was trained on z_vae only], h_in, c_in (1,1,hidden) -> z_t (1,hidden),
      h_out, c_out: one LSTM step; the runtime carries (h, c) from one tick to the next.
    policy:  z_t, x_t -> action (1,4) physical units (tanh(mean) * act_max), action_raw (1,4) = tanh(mean) in [-1,1].
    decoder: z_t -> recon (1,3,H,W) float32 in [0,1]: the LSTM head's past t-T, current, future t+T latents
      through the VAE decoder (the head is inside the graph).
    step:    encoder + memory + policy fused: depth_u8, x_t, h_in, c_in -> action, action_raw, z_t, z_vae, h_out, c_out.
    """
    f32 = "float32"
    img = TensorSpec("depth_u8", (1, 1, image_px, image_px), "uint8")
    x_t = TensorSpec("x_t", (1, x_dim), f32)
    z_vae = TensorSpec("z_vae", (1, z_dim), f32)
    z_t = TensorSpec("z_t", (1, hidden_dim), f32)
    h_in, c_in = TensorSpec("h_in", (1, 1, hidden_dim), f32), TensorSpec("c_in", (1, 1, hidden_dim), f32)
    h_out, c_out = TensorSpec("h_out", (1, 1, hidden_dim), f32), TensorSpec("c_out", (1, 1, hidden_dim), f32)
    action, action_raw = TensorSpec("action", (1, act_dim), f32), TensorSpec("action_raw", (1, act_dim), f32)
    mem_in = (z_vae, x_t, h_in, c_in) if memory_state_dim > 0 else (z_vae, h_in, c_in)
    return {
        "encoder": GraphSpec(GRAPH_FILES["encoder"], (img,), (z_vae,)),
        "memory": GraphSpec(GRAPH_FILES["memory"], mem_in, (z_t, h_out, c_out)),
        "policy": GraphSpec(GRAPH_FILES["policy"], (z_t, x_t), (action, action_raw)),
        "decoder": GraphSpec(GRAPH_FILES["decoder"], (z_t,), (TensorSpec("recon", (1, 3, image_px, image_px), f32),)),
        "step": GraphSpec(GRAPH_FILES["step"], (img, x_t, h_in, c_in), (action, action_raw, z_t, z_vae, h_out, c_out)),
    }


def check_contract(m: Manifest, where: str = MANIFEST_FILE) -> None:
    """Every graph the manifest lists has exactly the contract's I/O (names, shapes, dtypes); ManifestError otherwise."""
    x_dim = len(m.x_t.get("fields", ())) or 7
    contract = graph_contract(m.memory.z_dim, m.memory.state_dim, m.memory.hidden_dim, x_dim=x_dim,
                              act_dim=len(m.action.scale))
    for role, g in m.graphs.items():
        want = contract[role]
        if g.file != want.file:
            raise ManifestError(f"{where}: graphs.{role}.file is {g.file!r}; expected {want.file!r}")
        for kind, have, need in (("inputs", g.inputs, want.inputs), ("outputs", g.outputs, want.outputs)):
            if have != need:
                raise ManifestError(f"{where}: graphs.{role}.{kind} are {_fmt(have)}; this mavrl runs "
                                    f"{_fmt(need)} (memory z={m.memory.z_dim}, hidden={m.memory.hidden_dim})")
    check_depth_preprocessing(m, where)


def check_depth_preprocessing(m: Manifest, where: str = MANIFEST_FILE) -> None:
    """depth_preprocessing is a valid DepthPreprocessSpec whose image size is the encoder's input, so a bad one is
    refused at load rather than at the first frame in flight; ManifestError naming the field otherwise."""
    from mavrl_deploy.depth import DepthPreprocessSpec  # depth imports cv2: only when a model is checked

    try:
        spec = DepthPreprocessSpec.from_dict(m.depth_preprocessing, f"{where}: depth_preprocessing")
    except (ValueError, TypeError) as exc:
        raise ManifestError(str(exc)) from None
    encoder = m.graphs.get("encoder")
    if encoder is not None and encoder.inputs and len(encoder.inputs[0].shape) == 4:
        hw = tuple(encoder.inputs[0].shape[2:])
        if hw != (spec.size_px, spec.size_px):
            raise ManifestError(f"{where}: depth_preprocessing.size_px = {spec.size_px} but the encoder reads "
                                f"{hw[0]}x{hw[1]} images (graphs.encoder.inputs)")


def _fmt(specs: tuple[TensorSpec, ...]) -> str:
    return ", ".join(f"{t.name} {t.dtype}{list(t.shape)}" for t in specs)
