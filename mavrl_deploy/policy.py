"""The runtime policy: ONNX Runtime sessions over a verified model folder, one tick per depth image, and the LSTM memory.

`OnnxPolicy.load(model_dir, cfg)` verifies the folder (manifest.py: every sha256, no symlink out, not
writable by others), checks every graph's inputs and outputs against the manifest and the contract
the runtime feeds, picks execution providers from `cfg.providers` (TensorRT, CUDA, CPU; what it fell
back to is logged), and warms the sessions up. Each `step(depth_u8, x_t)` runs encoder -> memory ->
policy (or the fused step.onnx when the folder has one) and carries (h, c) to the next call;
`reset()` zeroes them at the start of every avoidance run, as training did at every episode start.

A non-finite output raises NonFiniteOutputError and leaves the memory as it was: the flight loop
turns it into a failsafe. This module imports onnxruntime and numpy, never torch (the flight daemon).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from mavrl_deploy.config import PACKAGE_ROOT, PolicyConfig
from mavrl_deploy.manifest import (
    GraphSpec,
    Manifest,
    ManifestError,
    check_contract,
    verify_model_dir,
)
from mavrl_deploy.observation import XT_VERSION
from mavrl_deploy.records import PolicyAction

log = logging.getLogger(__name__)

_ORT_TYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8", "tensor(int64)": "int64"}
CPU = "CPUExecutionProvider"


class PolicyLoadError(ManifestError):
    """A model folder's graphs do not match its manifest, or the sessions cannot be created as configured."""


class PolicyInputError(ValueError):
    """step() got a depth image or x_t of the wrong shape or dtype, or a non-finite x_t."""


class NonFiniteOutputError(RuntimeError):
    """A graph produced NaN or Inf; the memory was not advanced. The flight loop must failsafe."""

    def __init__(self, graph: str, output: str):
        super().__init__(f"{graph}.onnx output {output!r} is not finite (NaN or Inf); memory not advanced")
        self.graph, self.output = graph, output


@dataclass(frozen=True)
class PolicyStep:
    """One policy tick's result."""

    action: PolicyAction        # physical command: heading-frame acceleration (m/s^2) and yaw rate (rad/s)
    action_raw: np.ndarray      # (4,) float32 tanh(mean) in [-1, 1], before scaling by act_max
    z_t: np.ndarray             # (256,) float32 memory latent (LSTM output), what decoder.onnx reconstructs from
    z_vae: np.ndarray           # (64,) float32 VAE mean of this depth image


@dataclass(frozen=True)
class Reconstruction:
    """Depth images the decoder rebuilds from z_t (uint8, the network's input scale), and which ones were trained."""

    past_u8: np.ndarray         # (256, 256) image T steps ago
    current_u8: np.ndarray      # (256, 256) this tick's image
    future_u8: np.ndarray       # (256, 256) T steps ahead
    trained: tuple[bool, bool, bool]  # the recon terms (lambda_i of Eq. 2): an untrained one is not meaningful


def resolve_model_dir(model_dir: str | Path) -> Path:
    """An absolute path as is; a relative one against the package root (PolicyConfig.model_dir's rule)."""
    p = Path(model_dir).expanduser()
    return p if p.is_absolute() else PACKAGE_ROOT / p


def choose_providers(requested: tuple[str, ...] | list[str], available: list[str] | None = None) -> list[str]:
    """The requested providers this onnxruntime build has, in order, with CPU last; each skipped one is logged.

    An unknown name (a typo) is an error rather than a silent fall-back.
    """
    available = list(ort.get_available_providers() if available is None else available)
    known = set(ort.get_all_providers())
    chosen: list[str] = []
    for name in requested:
        if name not in known:
            raise PolicyLoadError(f"policy.providers: unknown execution provider {name!r}; expected names such as "
                                  "TensorrtExecutionProvider, CUDAExecutionProvider, CPUExecutionProvider")
        if name in available:
            if name not in chosen:
                chosen.append(name)
        else:
            log.warning("policy: execution provider %s is not available in this onnxruntime build (available: %s); "
                        "falling back to the next one", name, ", ".join(available))
    if CPU not in chosen:
        if not chosen:
            log.warning("policy: none of the requested providers (%s) is available; falling back to %s",
                        ", ".join(requested), CPU)
        chosen.append(CPU)  # ORT runs any node an accelerator cannot on the CPU provider
    return chosen


def _provider_options(name: str) -> dict:
    if name == "TensorrtExecutionProvider":
        # Building a TensorRT engine takes minutes on a Jetson: cache it outside the (read-only) model folder.
        # fp32 only: the export's parity check (<= 1e-4) was done in fp32.
        cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mavrl" / "tensorrt"
        return {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(cache), "trt_fp16_enable": "False"}
    return {}


def session_options(intra_op_threads: int) -> ort.SessionOptions:
    """Latency-oriented options: all graph optimisations, sequential execution, `intra_op_threads` threads."""
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(intra_op_threads)
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return so


def _check_io(role: str, sess: ort.InferenceSession, spec: GraphSpec, path: Path) -> None:
    for kind, have, want in (("input", sess.get_inputs(), spec.inputs), ("output", sess.get_outputs(), spec.outputs)):
        have_by = {a.name: a for a in have}
        if set(have_by) != {t.name for t in want}:
            raise PolicyLoadError(f"{path}: {kind}s are {sorted(have_by)}; the manifest lists "
                                  f"{[t.name for t in want]} for graphs.{role}")
        for t in want:
            a = have_by[t.name]
            dtype = _ORT_TYPES.get(a.type, a.type)
            shape = tuple(a.shape)
            if dtype != t.dtype or shape != t.shape:
                raise PolicyLoadError(f"{path}: {kind} {t.name!r} is {dtype}{list(shape)}; the manifest says "
                                      f"{t.dtype}{list(t.shape)} (graphs.{role})")


class OnnxPolicy:
    """encoder + memory + policy (or the fused step graph) over one model folder, with the LSTM state it owns."""

    def __init__(self, model_dir: Path, manifest: Manifest, sessions: dict[str, ort.InferenceSession],
                 providers: list[str], fused: bool):
        self.model_dir = model_dir
        self.manifest = manifest
        self.providers = providers          # what the sessions actually run on, in priority order
        self.fused = fused
        self._s = sessions
        mem = manifest.memory
        self._hidden = mem.hidden_dim
        self._x_dim = len(manifest.x_t.get("fields", ())) or 7
        self._memory_takes_x = mem.state_dim > 0
        self._h = np.zeros((1, 1, self._hidden), np.float32)
        self._c = np.zeros((1, 1, self._hidden), np.float32)
        self._image_shape = manifest.graphs["encoder"].inputs[0].shape  # (1, 1, H, W)
        self._latent_dim = manifest.graphs["encoder"].outputs[0].shape[-1]
        self.act_max = np.asarray(manifest.action.scale, np.float64)

    # ------------------------------------------------------------------------------------------ loading

    @classmethod
    def load(cls, model_dir: str | Path | None = None, cfg: PolicyConfig | None = None, *, fused: bool | None = None,
             warmup_steps: int = 5) -> OnnxPolicy:
        """Verify and open a model folder (default: cfg.model_dir); raises ManifestError / PolicyLoadError.

        fused: None = use step.onnx when the folder has one (export keeps it only when it measured faster),
        True = require it, False = run the three graphs.
        """
        cfg = cfg or PolicyConfig()
        root = resolve_model_dir(cfg.model_dir if model_dir is None else model_dir)
        manifest = verify_model_dir(root)
        root = root.resolve()
        check_contract(manifest, str(root / "manifest.json"))
        xt_version = manifest.x_t.get("version")
        if xt_version != XT_VERSION:
            raise PolicyLoadError(f"{root / 'manifest.json'}: x_t.version is {xt_version!r} but this mavrl computes "
                                  f"{XT_VERSION!r} (mavrl_deploy.observation); the model would see a different state vector")
        has_step = "step" in manifest.graphs
        if fused and not has_step:
            raise PolicyLoadError(f"{root}: fused=True but the manifest lists no step.onnx")
        use_fused = has_step if fused is None else bool(fused)
        # The three graphs are loaded even with the fused one: a flight encodes each frame as it arrives
        # (encode) and steps the memory and policy at the policy rate (step_encoded).
        roles = ["step", "encoder", "memory", "policy"] if use_fused else ["encoder", "memory", "policy"]
        if "decoder" in manifest.graphs:
            roles.append("decoder")
        providers = choose_providers(cfg.providers)
        sessions: dict[str, ort.InferenceSession] = {}
        actual: list[str] = []
        for role in roles:
            spec = manifest.graphs[role]
            path = root / spec.file
            model_bytes = path.read_bytes()
            # Hash the very bytes the session is built from, so a file swapped after verify_model_dir is caught.
            if _sha256(model_bytes) != manifest.files[spec.file]:
                raise ManifestError(f"{path}: sha256 changed while loading; refusing it")
            try:
                sess = ort.InferenceSession(model_bytes, sess_options=session_options(cfg.intra_op_threads),
                                            providers=[(p, _provider_options(p)) for p in providers])
            except Exception as exc:  # ORT raises its own Fail/InvalidGraph/... types
                raise PolicyLoadError(f"{path}: onnxruntime cannot load it: {exc}") from exc
            _check_io(role, sess, spec, path)
            sessions[role] = sess
            if not actual:
                actual = list(sess.get_providers())
        if actual and actual[0] != providers[0]:
            log.warning("policy: asked for %s but the session runs on %s (the provider failed to initialise)",
                        providers[0], actual[0])
        log.info("policy: %s loaded from %s on %s (%s)", manifest.name, root, ", ".join(actual),
                 "step(): fused step.onnx, encode/step_encoded: encoder+memory+policy" if use_fused
                 else "encoder+memory+policy")
        policy = cls(root, manifest, sessions, actual, use_fused)
        try:
            policy.warm_up(warmup_steps)
        except NonFiniteOutputError as exc:
            raise PolicyLoadError(f"{root}: refusing the model: on a neutral warm-up input {exc}") from exc
        return policy

    def warm_up(self, steps: int = 5) -> None:
        """Run a few ticks (mid-range depth, zero state) so allocations and kernel choices happen now, then reset."""
        depth = np.full(self._image_shape[2:], 128, np.uint8)
        x_t = np.zeros(self._x_dim, np.float32)
        for _ in range(max(0, int(steps))):
            out = self.step(depth, x_t)
            if self.fused:        # the split graphs too: a flight runs those (encode, step_encoded)
                self.step_encoded(self.encode(depth), x_t)
        if steps > 0 and "decoder" in self._s:
            self.reconstruct(out.z_t)
        self.reset()

    # ------------------------------------------------------------------------------------------ running

    @property
    def depth_spec(self):  # -> mavrl_deploy.depth.DepthPreprocessSpec
        """The depth preprocessing this model was trained with: pass it to depth.preprocess_depth(spec=...)."""
        from mavrl_deploy.depth import DepthPreprocessSpec

        return DepthPreprocessSpec.from_dict(self.manifest.depth_preprocessing, f"{self.model_dir}/manifest.json: "
                                             "depth_preprocessing")

    @property
    def has_decoder(self) -> bool:
        return "decoder" in self._s

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the LSTM memory (h, c), each (1, 1, hidden) float32."""
        return self._h.copy(), self._c.copy()

    def reset(self) -> None:
        """Forget the memory: zero (h, c), as at every training episode start."""
        self._h = np.zeros((1, 1, self._hidden), np.float32)
        self._c = np.zeros((1, 1, self._hidden), np.float32)

    def _inputs(self, depth_u8: np.ndarray, x_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._image(depth_u8), self._state(x_t)

    def _image(self, depth_u8: np.ndarray, what: str = "policy.step") -> np.ndarray:
        d = depth_u8
        if not isinstance(d, np.ndarray) or d.dtype != np.uint8 or d.shape != self._image_shape[2:]:
            got = f"{d.dtype}{list(d.shape)}" if isinstance(d, np.ndarray) else type(d).__name__
            raise PolicyInputError(f"{what}: depth_u8 must be uint8{list(self._image_shape[2:])} from "
                                   f"mavrl_deploy.depth.preprocess_depth; got {got}")
        if not d.flags.c_contiguous:
            d = np.ascontiguousarray(d)
        return d.reshape(self._image_shape)

    def _state(self, x_t: np.ndarray) -> np.ndarray:
        # Its finiteness is tested after the run, in _finish's one sum (see there).
        x = np.asarray(x_t, dtype=np.float32)
        if x.shape != (self._x_dim,):
            raise PolicyInputError(f"policy.step: x_t must have shape ({self._x_dim},) (observation.compute_x_t); "
                                   f"got {x.shape}")
        return x.reshape(1, self._x_dim)

    @property
    def frame_encoder(self):  # -> Callable[[np.ndarray], np.ndarray]
        """`encode`, for the flight loop's depth worker to run on each frame as it arrives (then step_encoded)."""
        return self.encode

    def encode(self, depth_u8: np.ndarray) -> np.ndarray:
        """The encoder alone: depth (256,256) uint8 -> z_vae (64,) float32, the VAE mean; the memory is untouched.

        With step_encoded this splits a tick in two, so that a pipeline encodes each frame as it arrives (the
        flight loop's depth worker) and steps the memory and policy at the policy rate on the newest code:
        encode + step_encoded = step (the same graphs; the fused step.onnx agrees to export's parity bound)."""
        (z_vae,) = self._s["encoder"].run(None, {"depth_u8": self._image(depth_u8, "policy.encode")})
        if not math.isfinite(float(z_vae.sum())):
            raise NonFiniteOutputError("encoder", "z_vae")
        return z_vae[0]

    def step_encoded(self, z_vae: np.ndarray, x_t: np.ndarray) -> PolicyStep:
        """One tick on an encoded image (encode's z_vae (64,)) + x_t (7,) -> action and latents; advances the memory."""
        z = np.asarray(z_vae, dtype=np.float32)
        if z.shape != (self._latent_dim,):
            raise PolicyInputError(f"policy.step_encoded: z_vae must have shape ({self._latent_dim},) (encode); "
                                   f"got {z.shape}")
        x = self._state(x_t)
        return self._memory_and_policy(z.reshape(1, self._latent_dim), x, (),
                                       (("policy.step_encoded", "z_vae", z), ("policy.step_encoded", "x_t", x)))

    def prime(self) -> bool:
        """Run the memory and policy graphs once on the current memory and a zero input, discarding what they
        return: their weights are then in the CPU's caches for the step that follows (on cold caches the two
        took 0.5-0.7 ms instead of ~0.15). The memory is not advanced. False for a fused-only folder."""
        if "memory" not in self._s or "policy" not in self._s:
            return False
        z = np.zeros((1, self._latent_dim), np.float32)
        x = np.zeros((1, self._x_dim), np.float32)
        feeds = {"z_vae": z, "h_in": self._h, "c_in": self._c}
        if self._memory_takes_x:
            feeds["x_t"] = x
        z_t, _, _ = self._s["memory"].run(None, feeds)
        self._s["policy"].run(None, {"z_t": z_t, "x_t": x})
        return True

    def step(self, depth_u8: np.ndarray, x_t: np.ndarray) -> PolicyStep:
        """One tick: depth (256,256) uint8 + x_t (7,) -> action and latents; advances the memory."""
        image, x = self._inputs(depth_u8, x_t)
        if self.fused:
            action, action_raw, z_t, z_vae, h, c = self._s["step"].run(
                None, {"depth_u8": image, "x_t": x, "h_in": self._h, "c_in": self._c})
            checks = (("step", "z_vae", z_vae), ("step", "z_t", z_t), ("step", "h_out", h), ("step", "c_out", c),
                      ("step", "action", action))
        else:
            (z_vae,) = self._s["encoder"].run(None, {"depth_u8": image})
            return self._memory_and_policy(z_vae, x, (("encoder", "z_vae", z_vae),), (("policy.step", "x_t", x),))
        return self._finish(action, action_raw, z_t, z_vae, h, c, checks, (("policy.step", "x_t", x),))

    def _memory_and_policy(self, z_vae: np.ndarray, x: np.ndarray, checks: tuple, inputs: tuple) -> PolicyStep:
        feeds = {"z_vae": z_vae, "h_in": self._h, "c_in": self._c}
        if self._memory_takes_x:
            feeds["x_t"] = x
        z_t, h, c = self._s["memory"].run(None, feeds)
        action, action_raw = self._s["policy"].run(None, {"z_t": z_t, "x_t": x})
        checks = (*checks, ("memory", "z_t", z_t), ("memory", "h_out", h), ("memory", "c_out", c),
                  ("policy", "action", action))
        return self._finish(action, action_raw, z_t, z_vae, h, c, checks, inputs)

    def _finish(self, action, action_raw, z_t, z_vae, h, c, checks, inputs) -> PolicyStep:
        # NaN and Inf propagate through a sum: one cheap test per tick over the inputs and outputs, the
        # per-array test only when it trips (a finite overflow of the sum then passes). The inputs are in it
        # because a graph need not pass them on: ONNX Runtime's LSTM clamps its gate inputs, so a NaN code or
        # an infinite x_t comes out of the memory as a finite state (and z_vae is summed for the same reason).
        # One sum after the run rather than a test before it: each distinct numpy call costs ~20 us on the
        # caches the graphs just flushed.
        total = float(action.sum()) + float(z_vae.sum()) + float(z_t.sum()) + float(h.sum()) + float(c.sum())
        for _, _, arr in inputs:
            total += float(arr.sum())
        if not math.isfinite(total):
            for what, name, arr in inputs:
                if not np.isfinite(arr).all():
                    raise PolicyInputError(f"{what}: {name} is not finite: {arr.reshape(-1).tolist()}")
            for graph, name, arr in checks:
                if not np.isfinite(arr).all():
                    raise NonFiniteOutputError(graph, name)
        self._h, self._c = h, c
        a = action[0].astype(np.float64)
        return PolicyStep(PolicyAction(accel_heading_m_s2=a[:3], yaw_rate_rad_s=float(a[3])),
                          action_raw[0], z_t[0], z_vae[0])

    def reconstruct(self, z_t: np.ndarray) -> Reconstruction:
        """Decode z_t (256,) into the past / current / future depth images (decoder.onnx; for logs, not for control)."""
        if "decoder" not in self._s:
            raise PolicyLoadError(f"{self.model_dir}: this model folder has no decoder.onnx")
        z = np.asarray(z_t, dtype=np.float32)
        if z.shape != (self._hidden,):
            raise PolicyInputError(f"policy.reconstruct: z_t must have shape ({self._hidden},); got {z.shape}")
        (recon,) = self._s["decoder"].run(None, {"z_t": z.reshape(1, self._hidden)})
        if not np.isfinite(recon).all():
            raise NonFiniteOutputError("decoder", "recon")
        imgs = np.clip(np.rint(recon[0] * 255.0), 0, 255).astype(np.uint8)
        return Reconstruction(imgs[0], imgs[1], imgs[2], self.manifest.memory.recon_terms)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


__all__ = ["OnnxPolicy", "PolicyStep", "Reconstruction", "PolicyLoadError", "PolicyInputError", "NonFiniteOutputError",
           "ManifestError", "choose_providers", "resolve_model_dir", "session_options"]
