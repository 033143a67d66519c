"""The benchmark's trained baselines: fixed-speed (paper §V-B) and current-only latent (I_t), warm-started from a model.

Training either variant from scratch takes hours on the project's CPU, so both start from the shipped model's
torch weights and get the same PPO budget on the same map sequence as the shipped model's own stage-5 run
would have seen next (MapSchedule iterations continuing from the warm start's step count), with the same
learning-rate schedule (1e-4 decaying linearly to 0 at the run's total steps):

- fixed-speed: PPO fine-tuning of the shipped policy with the velocity term of paper Eq. 5 replaced by
  lambda_v * |v_hor - v_desire| (paper §V-B; lambda_v "high, but lower than the collision penalty").
- current-only: stage 4 again with recon terms (0, 1, 0) on the shipped run's collected depth sequences (read
  only; the latents of the frozen VAE are reused when its weights match), then PPO fine-tuning of the shipped
  policy on the new latent.
- continued: the same PPO fine-tuning with nothing changed (reward, latent): the control that gives the shipped
  model the variants' extra steps, so a difference is the variant's and not the budget's.

The critic of the shipped model is not part of its checkpoint (policy.pt is the deterministic actor); the
value network and log std come from the shipped run's SB3 file (stage5_ppo/ppo.zip, read only), so both
variants start PPO with the same critic. Outputs go to RUN_DIR (runs/bench_*): stage4_memory/ (current-only),
stage5_ppo/ (progress.csv, curves.png, ppo.zip, ckpt/), variant.json.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.env import RUNNING, EnvConfig, KinematicBatch, MapInfo

VARIANTS = ("fixed-speed", "current-only", "continued")
DEFAULT_V_DESIRE_M_S = 1.7  # about the shipped model's mean speed on the benchmark's dense groups (matched mean speed)
DEFAULT_LAMBDA_V_FIXED = -0.05  # per step and m/s of speed error: 25x |lambda_b|, far below r_collision = -2
CURRENT_ONLY_TERMS = (False, True, False)


def fixed_speed_velocity_term(v_hor_m_s: np.ndarray, v_desire_m_s: float, lambda_v: float) -> np.ndarray:
    """Paper §V-B: the fixed-speed velocity penalty lambda_v * |v_hor - v_desire| (lambda_v < 0)."""
    return lambda_v * np.abs(np.asarray(v_hor_m_s, dtype=np.float64) - v_desire_m_s)


def default_velocity_term(v_hor_m_s: np.ndarray, cfg: EnvConfig) -> np.ndarray:
    """The varying-speed velocity term of sim_bridge.env.progress_reward: lambda_v * v_hor above v_max only."""
    v = np.asarray(v_hor_m_s, dtype=np.float64)
    return np.where(v > cfg.v_max_m_s, cfg.lambda_v * v, 0.0)


class FixedSpeedBatch(KinematicBatch):
    """KinematicBatch whose running-step reward has the fixed-speed velocity term instead of Eq. 5's (§V-B)."""

    def __init__(self, *args: Any, v_desire_m_s: float = DEFAULT_V_DESIRE_M_S, lambda_v: float = DEFAULT_LAMBDA_V_FIXED,
                 **kwargs: Any):
        if v_desire_m_s <= 0.0 or lambda_v >= 0.0:
            raise ValueError(f"FixedSpeedBatch: v_desire_m_s must be > 0 and lambda_v < 0, got {v_desire_m_s}, {lambda_v}")
        self.v_desire_m_s, self.lambda_v_fixed = float(v_desire_m_s), float(lambda_v)
        super().__init__(*args, **kwargs)

    def step(self, action_unit: np.ndarray) -> dict[str, np.ndarray]:
        res = super().step(action_unit)
        v_hor = res["x_t"][:, 1].astype(np.float64)
        running = res["outcome"] == RUNNING
        # Terminal rewards (arrive / collide / exceed) replace the shaping term in env.step; only running steps change.
        delta = np.where(running, fixed_speed_velocity_term(v_hor, self.v_desire_m_s, self.lambda_v_fixed)
                         - default_velocity_term(v_hor, self.cfg), 0.0)
        self.ep_return += delta
        res["reward"] = (res["reward"].astype(np.float64) + delta).astype(np.float32)
        res["ep_return"] = self.ep_return.copy()
        return res


def _read_sb3_policy_state(zip_path: Path) -> dict[str, Any]:
    """The policy state_dict inside an SB3 save file (policy.pth), loaded on CPU without building the model."""
    import torch

    with zipfile.ZipFile(zip_path) as z:
        if "policy.pth" not in z.namelist():
            raise ValueError(f"{zip_path}: no policy.pth; expected a stable-baselines3 PPO save file")
        data = z.read("policy.pth")
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def warm_start_policy(policy: Any, actor: Any, critic_state: dict[str, Any] | None) -> None:
    """Copy a DeterministicActor's weights into an SB3 MavrlActorCriticPolicy, and the critic + log std from an
    SB3 policy state (keys mlp_extractor.value_net.*, value_net.*, log_std) when given."""
    import torch

    policy.mlp_extractor.policy_net.load_state_dict(actor.pi_net.state_dict())
    policy.action_net.load_state_dict(actor.action_net.state_dict())
    if critic_state:
        own = policy.state_dict()
        keys = [k for k in critic_state if k.startswith(("mlp_extractor.value_net.", "value_net.")) or k == "log_std"]
        for k in keys:
            if k not in own or own[k].shape != critic_state[k].shape:
                raise ValueError(f"critic warm start: {k} has shape {tuple(critic_state[k].shape)}, the policy expects "
                                 f"{None if k not in own else tuple(own[k].shape)}")
        with torch.no_grad():
            policy.load_state_dict({**own, **{k: critic_state[k] for k in keys}})


def _link_or_copy_collect(source_run: Path, run_dir: Path) -> None:
    """run_dir/stage2_collect -> the source run's (a symlink: the data is only read)."""
    src = (source_run / "stage2_collect").resolve()
    if not any(src.glob("seq_*.npz")):
        raise FileNotFoundError(f"{src}: no seq_*.npz; the current-only variant retrains the LSTM on a run's collected depth")
    dst = run_dir / "stage2_collect"
    if not dst.exists():
        dst.symlink_to(src, target_is_directory=True)


def train_current_only_memory(run_dir: Path, model_torch: Path, source_run: Path, minutes: float, seed: int = 0,
                              threads: int = 1) -> dict[str, Any]:
    """Stage 4 with recon (0, 1, 0) in run_dir, the VAE frozen at model_torch's; returns the stage summary."""
    import torch

    from mavrl_deploy.learning.checkpoint import load_checkpoint
    from mavrl_deploy.learning.train_config import MemoryConfig, TrainConfig
    from mavrl_deploy.learning.train_memory import run_train_memory

    vae, _, _, _ = load_checkpoint(model_torch)
    _link_or_copy_collect(source_run, run_dir)
    (run_dir / "stage3_vae").mkdir(parents=True, exist_ok=True)
    torch.save(vae.state_dict(), run_dir / "stage3_vae" / "vae.pt")
    # The frozen encoder's latents of the collected images depend only on the VAE: reuse the source run's when its
    # VAE is the model's (saves encoding ~24k images).
    src_lat, src_vae = source_run / "stage4_memory" / "latents.npz", source_run / "stage3_vae" / "vae.pt"
    dst_lat = run_dir / "stage4_memory" / "latents.npz"
    if src_lat.is_file() and src_vae.is_file() and not dst_lat.exists():
        a, b = torch.load(src_vae, weights_only=True), vae.state_dict()
        if set(a) == set(b) and all(torch.equal(a[k].float(), b[k].float()) for k in a):
            dst_lat.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src_lat, dst_lat)
    cfg = TrainConfig(seed=seed, torch_threads=threads,
                      memory=dataclasses.replace(MemoryConfig(), recon_terms=CURRENT_ONLY_TERMS, max_minutes=float(minutes)))
    return run_train_memory(run_dir, cfg, resume=True)


def _lr_schedule(lr0: float, total_steps: int, start_steps: int, budget: int):  # noqa: ANN202 - SB3 schedule
    """The shipped run's schedule continued: lr0 x (1 - t / total_steps) at absolute step t. SB3 (learn with
    reset_num_timesteps=False) passes progress_remaining = 1 - t / (start_steps + budget)."""

    def schedule(progress_remaining: float) -> float:
        t = (1.0 - progress_remaining) * (start_steps + budget)
        return lr0 * max(1.0 - t / total_steps, 0.0)

    return schedule


def finetune_ppo(run_dir: Path, variant: str, model_torch: Path, source_run: Path, steps: int, seed: int = 0,
                 threads: int = 1, v_desire_m_s: float = DEFAULT_V_DESIRE_M_S, lambda_v: float = DEFAULT_LAMBDA_V_FIXED,
                 n_envs: int | None = None) -> dict[str, Any]:
    """PPO fine-tuning of model_torch's policy for `steps` env steps (stage-5 hyper-parameters of the source run)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from mavrl_deploy.learning.actor_critic import MavrlActorCriticPolicy
    from mavrl_deploy.learning.checkpoint import load_checkpoint, save_checkpoint
    from mavrl_deploy.learning.encoder import FrozenEncoder
    from mavrl_deploy.learning.ppo_stage import MapSchedule, StageCallback
    from mavrl_deploy.learning.runio import LOG, mark_done, plot_curves, write_json
    from mavrl_deploy.learning.stages import load_trained_memory
    from mavrl_deploy.learning.train_config import from_dict
    from sim_bridge.env import MavrlVecEnv

    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}: expected one of {VARIANTS}")
    torch.set_num_threads(threads)
    vae, memory, actor, ck = load_checkpoint(model_torch)
    if variant == "current-only":
        memory = load_trained_memory(run_dir)
    train_cfg = from_dict(ck["training"]["config"])
    pc = train_cfg.ppo if n_envs is None else dataclasses.replace(train_cfg.ppo, n_envs=int(n_envs))
    start_steps = int(ck["training"].get("num_timesteps", 0))
    env_cfg = EnvConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["training"]["env"].items()})
    stage_dir = run_dir / "stage5_ppo"
    stage_dir.mkdir(parents=True, exist_ok=True)
    schedule = MapSchedule("ppo", pc, train_cfg.seed, env_cfg)
    steps_per_iter = pc.n_envs * pc.n_steps
    first: MapInfo = schedule.get(start_steps // steps_per_iter)
    if variant == "fixed-speed":
        batch: KinematicBatch = FixedSpeedBatch(pc.n_envs, first, env_cfg, seed=seed + start_steps,
                                                v_desire_m_s=v_desire_m_s, lambda_v=lambda_v)
    else:
        batch = KinematicBatch(pc.n_envs, first, env_cfg, seed=seed + start_steps)
    env = MavrlVecEnv(batch, FrozenEncoder(vae, memory, pc.n_envs, precision=train_cfg.encoder_precision),
                      lanes=train_cfg.env_lanes)
    lr = _lr_schedule(pc.learning_rate, pc.total_steps, start_steps, steps)
    model = PPO(MavrlActorCriticPolicy, env, learning_rate=lr, n_steps=pc.n_steps, batch_size=pc.batch_size,
                n_epochs=pc.n_epochs, gamma=pc.gamma, gae_lambda=pc.gae_lambda, clip_range=pc.clip_range, vf_coef=pc.vf_coef,
                max_grad_norm=pc.max_grad_norm, ent_coef=pc.ent_coef, seed=seed, device="cpu", verbose=0)
    critic_zip = source_run / "stage5_ppo" / "ppo.zip"
    critic = _read_sb3_policy_state(critic_zip) if critic_zip.is_file() else None
    warm_start_policy(model.policy, actor, critic)
    model.num_timesteps = start_steps  # the map schedule and the learning rate continue from the warm start
    model.set_logger(configure(str(stage_dir / "sb3" / time.strftime("%Y%m%d-%H%M%S")), ["csv"]))
    info = {"variant": variant, "warm_start": str(model_torch), "warm_start_steps": start_steps, "budget_steps": int(steps),
            "critic_from": str(critic_zip) if critic else None, "seed": seed, "n_envs": pc.n_envs,
            "v_desire_m_s": v_desire_m_s if variant == "fixed-speed" else None,
            "lambda_v_fixed": lambda_v if variant == "fixed-speed" else None,
            "recon_terms": list(memory.recon_terms)}
    write_json(run_dir / "variant.json", info)
    ck_config = {"training": {**ck["training"], "stage": "ppo", "variant": info}}

    def save() -> None:
        tmp = stage_dir / "ppo.tmp.zip"
        model.save(tmp)
        os.replace(tmp, stage_dir / "ppo.zip")
        ck_config["training"]["num_timesteps"] = int(model.num_timesteps)
        save_checkpoint(stage_dir / "ckpt", vae, memory, model.policy, ck_config)
        write_json(stage_dir / "state.json", {"num_timesteps": int(model.num_timesteps), "budget_end": start_steps + steps})
        LOG.info("bench %s: checkpoint at %d steps -> %s", variant, model.num_timesteps, stage_dir)

    cb = StageCallback(stage_dir, env, schedule, steps_per_iter, save, pc.checkpoint_every_s, start_steps + steps)
    t0 = time.monotonic()
    LOG.info("bench %s: fine-tuning %s for %d steps from %d (%d envs)", variant, model_torch, steps, start_steps, pc.n_envs)
    try:
        model.learn(total_timesteps=int(steps), callback=cb, reset_num_timesteps=False, log_interval=1)
    finally:
        save()
        schedule.close()
    plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "timesteps",
                ["ep_return_mean", "success_rate", "collision_rate", "speed_mean_m_s"], f"bench {variant}: PPO fine-tuning")
    summary = {**info, "num_timesteps": int(model.num_timesteps), "wall_s": time.monotonic() - t0,
               "checkpoint": str(stage_dir / "ckpt")}
    if model.num_timesteps >= start_steps + steps:
        mark_done(stage_dir, summary)
    return summary


def train_variant(variant: str, run_dir: Path, model_dir: Path, source_run: Path, steps: int, memory_minutes: float = 10.0,
                  seed: int = 0, threads: int = 1, v_desire_m_s: float = DEFAULT_V_DESIRE_M_S,
                  lambda_v: float = DEFAULT_LAMBDA_V_FIXED, n_envs: int | None = None) -> dict[str, Any]:
    """The whole variant: (current-only: stage 4 with I_t only), PPO fine-tuning; the checkpoint in stage5_ppo/ckpt."""
    from mavrl_deploy.learning.runio import setup_logging, stage_done

    run_dir.mkdir(parents=True, exist_ok=True)
    setup_logging(run_dir)
    model_torch = model_dir / "torch" if (model_dir / "torch" / "config.json").is_file() else model_dir
    out: dict[str, Any] = {}
    if variant == "current-only" and not stage_done(run_dir / "stage4_memory"):
        out["memory"] = train_current_only_memory(run_dir, model_torch, source_run, memory_minutes, seed, threads)
    if not stage_done(run_dir / "stage5_ppo"):
        out["ppo"] = finetune_ppo(run_dir, variant, model_torch, source_run, steps, seed, threads, v_desire_m_s, lambda_v,
                                  n_envs)
    (run_dir / "variant_done.json").write_text(json.dumps(out, indent=2, default=str))
    return out
