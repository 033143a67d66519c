"""Stage 2: fly the stage-1 policy (stochastic) on maps of every density and store depth sequences for the VAE and LSTM.

Each file `stage2_collect/seq_NNNNN.npz` holds one chunk of `seq_len` steps from `n_envs` drones on one map:
images (E, L, 256, 256) uint8 (mavrl_deploy.depth output), x_t (E, L, 7) float32, starts (E, L) bool (an
episode begins at this step: the LSTM resets there), actions (E, L, 4) float32 in [-1, 1]. Episodes end
as in training (collision, bounds, arrival, timeout) and the drone respawns, so no image is taken inside
an obstacle. Resumable: finished files are kept and skipped.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO

from mavrl_deploy.learning import maps
from mavrl_deploy.learning.runio import LOG, mark_done
from mavrl_deploy.learning.stages import PPO_DIRS, make_vec_env, stage_modules
from mavrl_deploy.learning.train_config import TrainConfig
from sim_bridge.env import EnvConfig

STAGE_DIR = "stage2_collect"


def sequence_files(run_dir: Path) -> list[Path]:
    """The collected files in order."""
    return sorted((run_dir / STAGE_DIR).glob("seq_*.npz"))


def run_collect(run_dir: Path, cfg: TrainConfig, resume: bool = False) -> dict[str, Any]:
    cc = cfg.collect
    out = run_dir / STAGE_DIR
    if sequence_files(run_dir) and not resume:
        raise FileExistsError(f"{out}: collected files exist; pass --resume to continue or use another --run-dir")
    out.mkdir(parents=True, exist_ok=True)
    policy_zip = run_dir / PPO_DIRS["ppo_free"] / "ppo.zip"
    if not policy_zip.is_file():
        raise FileNotFoundError(f"{policy_zip}: missing; run stage 1 (`mavrl train ppo-free`) first")
    torch.set_num_threads(cfg.torch_threads)
    env_cfg = EnvConfig()
    vae, memory = stage_modules(run_dir, "ppo_free", cfg)  # the same seeded random networks stage 1 saw
    rng = np.random.default_rng([cfg.seed, 2])
    radii = rng.uniform(*cc.radius_m, cc.n_files)
    base = maps.COLLECT_SEED_BASE + 50_000 * cfg.seed
    env = None
    model = None
    t0 = time.monotonic()
    n_images = 0
    for k in range(cc.n_files):
        path = out / f"seq_{k:05d}.npz"
        if path.is_file():
            continue
        m = maps.make_map(base + k, float(radii[k]), env_cfg, map_id=base + k)
        if env is None:
            env = make_vec_env(vae, memory, m, cc.n_envs, cfg.seed + 7, env_cfg, precision=cfg.encoder_precision,
                               lanes=cfg.env_lanes)
            model = PPO.load(policy_zip, env=env, device="cpu")
        env.batch.set_world(m)
        obs = env.reset()
        e, length = cc.n_envs, cc.seq_len
        images = np.empty((e, length, 256, 256), dtype=np.uint8)
        x_t = np.empty((e, length, 7), dtype=np.float32)
        starts = np.zeros((e, length), dtype=bool)
        actions = np.empty((e, length, 4), dtype=np.float32)
        outcomes: dict[str, int] = {}
        start_flags = np.ones(e, dtype=bool)
        for t in range(length):
            images[:, t] = env.last_images
            x_t[:, t] = env.last_x_t
            starts[:, t] = start_flags
            act, _ = model.predict(obs, deterministic=cc.deterministic)
            actions[:, t] = act
            obs, _, done, infos = env.step(act)
            start_flags = done
            for info in infos:
                if "outcome" in info:
                    outcomes[info["outcome"]] = outcomes.get(info["outcome"], 0) + 1
        tmp = out / f".seq_{k:05d}.tmp.npz"
        np.savez_compressed(tmp, images=images, x_t=x_t, starts=starts, actions=actions,
                            radius_m=np.float64(radii[k]), map_seed=np.int64(base + k), trav_m=np.float64(m.trav_m))
        os.replace(tmp, path)
        n_images += e * length
        LOG.info("collect: %s (%d x %d steps, r %.2f m, TRAV %.1f m, episodes %s) %.0f images/s", path.name, e, length,
                 radii[k], m.trav_m, outcomes, n_images / max(time.monotonic() - t0, 1e-9))
    files = sequence_files(run_dir)
    summary = {"files": len(files), "images": int(sum(cc.n_envs * cc.seq_len for _ in files))}
    if len(files) >= cc.n_files:
        mark_done(out, summary)
    return summary


def load_sequences(files: list[Path]) -> dict[str, np.ndarray]:
    """Concatenate files into (S, L, ...) arrays: images, x_t, starts (S = files x envs per file)."""
    if not files:
        raise FileNotFoundError("no collected sequence files (stage2_collect/seq_*.npz); run `mavrl train collect` first")
    parts: dict[str, list[np.ndarray]] = {"images": [], "x_t": [], "starts": []}
    for f in files:
        with np.load(f) as d:
            for key in parts:
                if key not in d:
                    raise ValueError(f"{f}: missing array '{key}'; expected images, x_t, starts, actions")
                parts[key].append(d[key])
    lengths = {p.shape[1] for p in parts["images"]}
    if len(lengths) != 1:
        raise ValueError(f"collected files have different sequence lengths {sorted(lengths)}; collect them with one seq_len")
    return {k: np.concatenate(v, axis=0) for k, v in parts.items()}
