"""Checkpoint files shared by training, export and tests: vae.pt, memory.pt, policy.pt (fp32 state_dicts) + config.json."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mavrl_deploy.depth import DEFAULT_SPEC
from mavrl_deploy.learning.actor_critic import ACT_MAX, DeterministicActor, MavrlActorCriticPolicy
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.vae import VAE
from mavrl_deploy.observation import STATE_DIM, XT_FIELDS, XT_VERSION

CHECKPOINT_FORMAT = "mavrl-checkpoint-v1"
CHECKPOINT_FILES = ("vae.pt", "memory.pt", "policy.pt", "config.json")
POLICY_PERIOD_S = 0.1  # the training sim_dt; the LSTM horizon T is counted in these steps
# How depth becomes network input: mavrl_deploy.depth's spec record (DepthPreprocessSpec.to_dict, what export
# reads back with from_dict), applied by the one function sim, training and flight share.
DEPTH_PREPROCESSING = DEFAULT_SPEC.to_dict()
DEPTH_PREPROCESSING_NOTE = ("mavrl_deploy.depth.preprocess_depth(z16 depth, intrinsics, depth_scale_m) -> uint8 (256, 256); "
                            "network input = uint8 / 255 as float32 (B, 1, 256, 256)")


class CheckpointError(ValueError):
    """A checkpoint directory is missing a file or holds weights that do not match its config.json."""


def network_config(vae: VAE, memory: MemoryLSTM, actor: DeterministicActor) -> dict[str, Any]:
    """The hyper-parameters that rebuild the three modules, read off the modules themselves."""
    return {
        "latent_dim": vae.latent_dim,
        "state_dim": memory.state_dim,
        "hidden_dim": memory.hidden_dim,
        "recon_terms": list(memory.recon_terms),
        "horizon_steps": memory.horizon_steps,
        "obs_dim": actor.obs_dim,
        "act_dim": actor.act_dim,
        "pi_hidden": list(actor.hidden),
    }


def _as_actor(actor: nn.Module) -> DeterministicActor:
    if isinstance(actor, DeterministicActor):
        return actor
    if isinstance(actor, MavrlActorCriticPolicy):
        return DeterministicActor.from_policy(actor)
    raise CheckpointError("save_checkpoint: actor must be a DeterministicActor or MavrlActorCriticPolicy, "
                          f"got {type(actor).__name__}")


def _fp32_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", torch.float32).clone() for k, v in module.state_dict().items()}


def _atomic_torch_save(obj: Any, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    torch.save(obj, tmp)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; checkpoints are shared files
    os.replace(tmp, path)


def save_checkpoint(directory: str | Path, vae: VAE, memory: MemoryLSTM, actor: nn.Module, config: dict[str, Any]) -> Path:
    """Write the four files into `directory` (created), each atomically; returns the directory.

    `config` is merged over the standard fields (network hyper-parameters from the modules, act_max, policy
    period, T, recon terms, depth preprocessing spec, x_t version); put the training config under "training".
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    det = _as_actor(actor)
    net = network_config(vae, memory, det)
    full: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "network": net,
        "act_max": list(ACT_MAX),
        "policy_period_s": POLICY_PERIOD_S,
        "horizon_steps": memory.horizon_steps,
        "recon_terms": {"past": memory.recon_terms[0], "current": memory.recon_terms[1], "future": memory.recon_terms[2]},
        "depth_preprocessing": DEPTH_PREPROCESSING,
        "depth_preprocessing_note": DEPTH_PREPROCESSING_NOTE,
        "x_t": {"version": XT_VERSION, "fields": list(XT_FIELDS)},
        "observation": "[z_t (memory hidden, 256), x_t (7)] float32",
    }
    full.update({k: v for k, v in dict(config).items() if k not in ("network", "format")})
    _atomic_torch_save(_fp32_state(vae), out / "vae.pt")
    _atomic_torch_save(_fp32_state(memory), out / "memory.pt")
    _atomic_torch_save(_fp32_state(det), out / "policy.pt")
    tmp = out / ".config.json.tmp"
    tmp.write_text(json.dumps(full, indent=2, sort_keys=True))
    os.replace(tmp, out / "config.json")
    return out


def read_config(directory: str | Path) -> dict[str, Any]:
    """config.json of a checkpoint directory, with a clear error if it is missing or not a mavrl checkpoint."""
    path = Path(directory) / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{path}: missing; a checkpoint directory holds {', '.join(CHECKPOINT_FILES)}")
    try:
        cfg = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: not valid JSON ({exc})") from exc
    if cfg.get("format") != CHECKPOINT_FORMAT or "network" not in cfg:
        raise CheckpointError(f"{path}: format {cfg.get('format')!r}, expected {CHECKPOINT_FORMAT!r} with a 'network' table")
    return cfg


def build_modules(net: dict[str, Any]) -> tuple[VAE, MemoryLSTM, DeterministicActor]:
    """Fresh (untrained) modules with the shapes a checkpoint's config['network'] names."""
    vae = VAE(latent_dim=int(net["latent_dim"]))
    memory = MemoryLSTM(z_dim=int(net["latent_dim"]), state_dim=int(net["state_dim"]), hidden_dim=int(net["hidden_dim"]),
                        recon_terms=tuple(bool(t) for t in net["recon_terms"]), horizon_steps=int(net["horizon_steps"]))
    actor = DeterministicActor(int(net["obs_dim"]), int(net["act_dim"]), tuple(int(h) for h in net["pi_hidden"]))
    return vae, memory, actor


def load_checkpoint(directory: str | Path) -> tuple[VAE, MemoryLSTM, DeterministicActor, dict[str, Any]]:
    """(vae, memory, actor, config) from a checkpoint directory, all fp32, in eval mode."""
    d = Path(directory)
    cfg = read_config(d)
    modules = build_modules(cfg["network"])
    for name, module in zip(("vae.pt", "memory.pt", "policy.pt"), modules, strict=True):
        path = d / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing; a checkpoint directory holds {', '.join(CHECKPOINT_FILES)}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        try:
            module.load_state_dict(state)
        except RuntimeError as exc:
            raise CheckpointError(f"{path}: weights do not match config.json 'network' ({exc})") from exc
        module.float().eval()
    return modules[0], modules[1], modules[2], cfg


def make_random_checkpoint(directory: str | Path, seed: int = 0, recon_terms: tuple[bool, bool, bool] = (True, True, False),
                           horizon_steps: int = 10) -> Path:
    """A complete checkpoint of randomly initialised networks (seeded): for tests and for the export engineer."""
    gen_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(int(seed))
        vae = VAE()
        memory = MemoryLSTM(state_dim=STATE_DIM, recon_terms=recon_terms, horizon_steps=horizon_steps)
        actor = DeterministicActor()
    finally:
        torch.random.set_rng_state(gen_state)
    return save_checkpoint(directory, vae, memory, actor, {"training": {"kind": "random", "seed": int(seed)}})
