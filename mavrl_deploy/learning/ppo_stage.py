"""Stages 1 and 5: PPO (stable-baselines3) on the flat [z_t, x_t] observation with the VAE and LSTM frozen.

Stage 1 flies obstacle-free maps with randomly initialised (seeded) VAE and LSTM, so the policy learns to
reach the goal from x_t; stage 5 loads the trained VAE (stage 3) and LSTM (stage 4) and retrains a fresh
policy over varying complexity: a warm-up at Poisson radius 10-12 m, then r = 3.0 + 2.4 u, with a new map
every iteration (paper §IV-C). Each env finishes its running episode in its old map, so a map change never
truncates an episode. Hyper-parameters are the reference's (train_config.PPOConfig).

Resumable: `ppo.zip` (SB3, with optimiser) and `ckpt/` (fp32 weights, checkpoint.save_checkpoint) are
rewritten every `checkpoint_every_s` and at the end; `--resume` continues from `ppo.zip` with the same
linear learning-rate schedule (it decays to 0 at total_steps).
"""

from __future__ import annotations

import concurrent.futures
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from tqdm import tqdm

from mavrl_deploy.learning import maps
from mavrl_deploy.learning.actor_critic import MavrlActorCriticPolicy
from mavrl_deploy.learning.checkpoint import save_checkpoint
from mavrl_deploy.learning.runio import LOG, append_csv, mark_done, plot_curves, read_json, write_json
from mavrl_deploy.learning.stages import PPO_DIRS, make_vec_env, stage_modules
from mavrl_deploy.learning.train_config import PPOConfig, TrainConfig, to_dict
from sim_bridge.env import EnvConfig, MapInfo, MavrlVecEnv

CURVE_KEYS = ["ep_return_mean", "success_rate", "collision_rate", "timeout_rate", "speed_mean_m_s", "radius_m",
              "env_steps_per_s"]


def linear_schedule(lr: float):
    """SB3 schedule: lr x progress_remaining (1 -> 0 over the stage's total_steps, also across resumes)."""

    def schedule(progress_remaining: float) -> float:
        return lr * max(progress_remaining, 0.0)

    return schedule


class MapSchedule:
    """The map of each PPO iteration, seeded by (stage, seed, iteration); the next one is built in a thread."""

    def __init__(self, stage: str, cfg: PPOConfig, seed: int, env_cfg: EnvConfig):
        self.stage, self.cfg, self.seed, self.env_cfg = stage, cfg, seed, env_cfg
        self.base = (maps.STAGE1_SEED_BASE if cfg.obstacle_free else maps.STAGE5_SEED_BASE) + 50_000 * seed
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self._futures: dict[int, concurrent.futures.Future] = {}

    def radius(self, iteration: int) -> float | None:
        if self.cfg.obstacle_free:
            return None
        return maps.curriculum_radius(iteration, self.cfg.warmup_iters, self.cfg.warmup_radius_m, self.cfg.radius_m, self.seed)

    def _build(self, iteration: int) -> MapInfo:
        return maps.make_map(self.base + iteration, self.radius(iteration), self.env_cfg, map_id=self.base + iteration)

    def get(self, iteration: int) -> MapInfo:
        fut = self._futures.pop(iteration, None)
        m = fut.result() if fut is not None else self._build(iteration)
        for k in list(self._futures):
            if k < iteration:
                self._futures.pop(k)
        if iteration + 1 not in self._futures:
            self._futures[iteration + 1] = self._pool.submit(self._build, iteration + 1)
        return m

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class StageCallback(BaseCallback):
    """New map per iteration, episode statistics per iteration (progress.csv, curves.png), periodic checkpoints."""

    def __init__(self, stage_dir: Path, env: MavrlVecEnv, schedule: MapSchedule, steps_per_iter: int,
                 save_fn: Any, every_s: float, total_steps: int, critic_warmup_iters: int = 0):
        super().__init__()
        self.stage_dir, self.vec, self.schedule = stage_dir, env, schedule
        self.steps_per_iter, self.save_fn, self.every_s, self.total_steps = steps_per_iter, save_fn, every_s, total_steps
        self.critic_warmup_iters = int(critic_warmup_iters)
        self.bar: tqdm | None = None
        self.episodes: list[dict] = []
        self.t_ckpt = time.monotonic()
        self.t_rollout = time.monotonic()
        self.radius: float | None = None
        self.trav = float("nan")

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total_steps, initial=self.model.num_timesteps, unit="step", desc=self.stage_dir.name,
                        dynamic_ncols=True, mininterval=5.0)

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def _on_rollout_start(self) -> None:
        it = self.model.num_timesteps // self.steps_per_iter
        set_actor_trainable(self.model.policy, it >= self.critic_warmup_iters)
        m = self.schedule.get(it)
        self.vec.batch.set_world(m)
        self.radius, self.trav = self.schedule.radius(it), m.trav_m
        self.t_rollout = time.monotonic()
        self.episodes = []

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.vec.num_envs)
        for info in self.locals["infos"]:
            if "outcome" in info:
                self.episodes.append(info)
        return True

    def _on_rollout_end(self) -> None:
        dt = max(time.monotonic() - self.t_rollout, 1e-9)
        eps = self.episodes
        n = len(eps)

        def rate(name: str) -> float:
            return sum(e["outcome"] == name for e in eps) / n if n else float("nan")

        speeds = [e["path_m"] / (e["episode"]["l"] * 0.1) for e in eps if e["episode"]["l"] > 0]
        it = self.model.num_timesteps // self.steps_per_iter
        row = {
            "iteration": it, "timesteps": self.model.num_timesteps, "wall_time": time.time(),
            "episodes": n, "ep_return_mean": float(np.mean([e["episode"]["r"] for e in eps])) if n else float("nan"),
            "ep_length_mean": float(np.mean([e["episode"]["l"] for e in eps])) if n else float("nan"),
            "success_rate": rate("arrived"), "collision_rate": rate("collision"), "exceed_rate": rate("exceed"),
            "timeout_rate": rate("timeout"), "speed_mean_m_s": float(np.mean(speeds)) if speeds else float("nan"),
            "radius_m": float("nan") if self.radius is None else self.radius, "trav_m": self.trav,
            "env_steps_per_s": self.steps_per_iter / dt,
        }
        append_csv(self.stage_dir / "progress.csv", row)
        LOG.info("%s it %d steps %d/%d: episodes %d return %.2f success %.2f collision %.2f timeout %.2f speed %.2f m/s "
                 "r %s, rollout %.0f steps/s", self.stage_dir.name, it, self.model.num_timesteps, self.total_steps, n,
                 row["ep_return_mean"], row["success_rate"], row["collision_rate"], row["timeout_rate"],
                 row["speed_mean_m_s"], "free" if self.radius is None else f"{self.radius:.2f} m", row["env_steps_per_s"])
        if it % 5 == 0:
            plot_curves(self.stage_dir / "progress.csv", self.stage_dir / "curves.png", "timesteps", CURVE_KEYS,
                        f"{self.stage_dir.name}: per-iteration rollout statistics")
        if time.monotonic() - self.t_ckpt >= self.every_s:
            self.save_fn()
            self.t_ckpt = time.monotonic()


def set_actor_trainable(policy: MavrlActorCriticPolicy, trainable: bool) -> None:
    """Freeze or free the actor (pi MLP, action head, log std): a warm-started actor waits while a fresh critic
    learns its values, so that the first advantages, noise from an untrained critic, do not undo it."""
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters()) + [policy.log_std]
    for p in params:
        p.requires_grad_(trainable)


def warm_start_from_imitation(policy: MavrlActorCriticPolicy, run_dir: Path) -> None:
    """Copy stage 5a's student into the PPO actor (the same MLP: pi [256, 256] + action head, tanh mean)."""
    from mavrl_deploy.learning.imitation import load_imitation_actor

    actor = load_imitation_actor(run_dir)
    policy.mlp_extractor.policy_net.load_state_dict(actor.pi_net.state_dict())
    policy.action_net.load_state_dict(actor.action_net.state_dict())


def run_ppo_stage(run_dir: Path, cfg: TrainConfig, stage: str, resume: bool = False) -> dict[str, Any]:
    """Train stage 1 ("ppo_free") or stage 5 ("ppo") up to its total_steps; returns the stage summary."""
    pc: PPOConfig = cfg.ppo_free if stage == "ppo_free" else cfg.ppo
    stage_dir = run_dir / PPO_DIRS[stage]
    zip_path = stage_dir / "ppo.zip"
    if zip_path.exists() and not resume:
        raise FileExistsError(f"{zip_path}: a {stage} run exists; pass --resume to continue it or use another --run-dir")
    stage_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    env_cfg = EnvConfig(v_max_m_s=pc.v_max_m_s)
    vae, memory = stage_modules(run_dir, stage, cfg)
    schedule = MapSchedule(stage, pc, cfg.seed, env_cfg)
    steps_per_iter = pc.n_envs * pc.n_steps
    lr = linear_schedule(pc.learning_rate)
    done_steps = int(read_json(stage_dir / "state.json", {}).get("num_timesteps", 0)) if zip_path.exists() else 0
    env = make_vec_env(vae, memory, schedule.get(done_steps // steps_per_iter), pc.n_envs, cfg.seed + done_steps,
                       env_cfg, precision=cfg.encoder_precision, lanes=cfg.env_lanes)
    if zip_path.exists():
        model = PPO.load(zip_path, env=env, device="cpu", custom_objects={"learning_rate": lr})
        LOG.info("%s: resumed from %s at %d steps", stage, zip_path, model.num_timesteps)
    else:
        model = PPO(MavrlActorCriticPolicy, env, learning_rate=lr, n_steps=pc.n_steps, batch_size=pc.batch_size,
                    n_epochs=pc.n_epochs, gamma=pc.gamma, gae_lambda=pc.gae_lambda, clip_range=pc.clip_range,
                    vf_coef=pc.vf_coef, max_grad_norm=pc.max_grad_norm, ent_coef=pc.ent_coef, seed=cfg.seed,
                    device="cpu", verbose=0, policy_kwargs={"log_std_init": pc.log_std_init})
        if pc.warm_start == "imitation":
            warm_start_from_imitation(model.policy, run_dir)
            LOG.info("%s: actor warm-started from %s", stage, run_dir / "stage5a_imitation" / "actor.pt")
    model.set_logger(configure(str(stage_dir / "sb3" / time.strftime("%Y%m%d-%H%M%S")), ["csv"]))
    ck_config = {"training": {"stage": stage, "config": to_dict(cfg), "env": to_dict(env_cfg)}}

    def save() -> None:
        tmp = stage_dir / "ppo.tmp.zip"
        model.save(tmp)
        os.replace(tmp, zip_path)
        ck_config["training"]["num_timesteps"] = int(model.num_timesteps)
        save_checkpoint(stage_dir / "ckpt", vae, memory, model.policy, ck_config)
        write_json(stage_dir / "state.json", {"num_timesteps": int(model.num_timesteps), "total_steps": pc.total_steps})
        LOG.info("%s: checkpoint at %d steps -> %s", stage, model.num_timesteps, stage_dir)

    remaining = pc.total_steps - int(model.num_timesteps)
    cb = StageCallback(stage_dir, env, schedule, steps_per_iter, save, pc.checkpoint_every_s, pc.total_steps,
                       critic_warmup_iters=pc.critic_warmup_iters if pc.warm_start != "none" else 0)
    t0 = time.monotonic()
    try:
        if remaining > 0:
            LOG.info("%s: training %d more steps (%d envs x %d steps per iteration, batch %d, %d epochs)", stage,
                     remaining, pc.n_envs, pc.n_steps, pc.batch_size, pc.n_epochs)
            model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False, log_interval=1)
    finally:
        save()
        schedule.close()
    plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "timesteps", CURVE_KEYS,
                f"{stage_dir.name}: per-iteration rollout statistics")
    summary = {"num_timesteps": int(model.num_timesteps), "wall_s": time.monotonic() - t0, "checkpoint": str(stage_dir / "ckpt")}
    if model.num_timesteps >= pc.total_steps:
        mark_done(stage_dir, summary)
    return summary
