"""Training-env throughput: env steps per second including rendering, depth preprocessing and the frozen encoder.

One step of the training VecEnv (sim_bridge.env.MavrlVecEnv) for B drones on a forest map (Poisson radius
4 m): Eq. 3 kinematics + swept collision, the level-camera render with the parametric stereo noise
(sim_bridge.camera.training.render_training_batch), mavrl_deploy.depth.preprocess_depth_batch, the frozen VAE
encoder + LSTM (mavrl_deploy.learning.encoder.FrozenEncoder), episode resets. The chosen configuration
(bf16 channels_last encoder, the training's torch thread count and env lanes: threads that each render and
encode a share of the batch) is timed against the baseline (fp32 NCHW encoder, one lane) and against the
same encoder in one lane, in alternating rounds, so the shared machine's load hits all alike; a breakdown
times each part alone. `--long` adds a whole PPO iteration (rollout + 10-epoch update) to give the end-to-end training rate.

    python bench/train_throughput.py             # about a minute
    python bench/train_throughput.py --long      # + one PPO iteration of 4,000 steps
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Idle OpenMP workers sleep (as `mavrl train` sets it): numba's camera pool otherwise spins after each frame and
# starves the torch encoder. Set before numba or torch load; `--spin` measures the default for comparison.
if "--spin" not in sys.argv:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS = REPO_ROOT / "bench" / "results" / "train_throughput.json"


def _env(vae, memory, n_envs: int, precision: str, channels_last: bool, seed: int = 0, lanes: int = 1):
    from mavrl_deploy.learning.encoder import FrozenEncoder
    from sim_bridge.env import EnvConfig, KinematicBatch, MavrlVecEnv, make_map_info
    from sim_bridge.world.generator import generate_world

    cfg = EnvConfig()
    world = generate_world(41, poisson_radius_m=4.0)
    batch = KinematicBatch(n_envs, make_map_info(world, cfg, 41), cfg, seed=seed)
    return MavrlVecEnv(batch, FrozenEncoder(vae, memory, n_envs, channels_last=channels_last, precision=precision),
                       lanes=lanes)


def _steps(env, n: int, rng: np.random.Generator, cpu: list[float] | None = None) -> list[float]:
    """Wall seconds per VecEnv step; this process's CPU seconds per step appended to cpu."""
    out = []
    for _ in range(n):
        a = rng.uniform(-1.0, 1.0, (env.num_envs, 4)).astype(np.float32) * np.array([0.3, 0.3, 0.05, 0.3], np.float32)
        a[:, 0] += 0.4  # fly forward, so the drones meet obstacles and episodes end and reset as in training
        t, c = time.perf_counter(), time.process_time()
        env.step(a)
        out.append(time.perf_counter() - t)
        if cpu is not None:
            cpu.append(time.process_time() - c)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-envs", type=int, default=40, help="drones per batch (training default 40)")
    ap.add_argument("--steps", type=int, default=15, help="timed steps per configuration per round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (training default 1)")
    ap.add_argument("--lanes", type=int, default=None, help="env lanes of the chosen configuration (default: training's)")
    ap.add_argument("--long", action="store_true", help="also time one PPO iteration (rollout + update)")
    ap.add_argument("--spin", action="store_true", help="leave OMP_WAIT_POLICY unset (OpenMP's spinning default)")
    args = ap.parse_args(argv)

    import torch

    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint
    from mavrl_deploy.learning.train_config import TrainConfig
    from mavrl_deploy.records import TRAINING_CAMERA

    lanes = TrainConfig().env_lanes if args.lanes is None else args.lanes
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        make_random_checkpoint(Path(tmp) / "ck", seed=0)
        vae, memory, _, _ = load_checkpoint(Path(tmp) / "ck")
    rng = np.random.default_rng(0)
    chosen = _env(vae, memory, args.n_envs, "bf16", True, lanes=lanes)
    one_lane = _env(vae, memory, args.n_envs, "bf16", True, lanes=1)
    base = _env(copy.deepcopy(vae), memory, args.n_envs, "fp32", False)  # own module: memory formats differ
    for env in (chosen, one_lane, base):
        env.reset()
        _steps(env, 3, rng)  # numba / oneDNN warm-up
    t_chosen: list[float] = []
    t_one: list[float] = []
    t_base: list[float] = []
    c_chosen: list[float] = []
    c_base: list[float] = []
    for _ in range(args.rounds):
        t_chosen += _steps(chosen, args.steps, rng, c_chosen)
        t_one += _steps(one_lane, args.steps, rng)
        t_base += _steps(base, args.steps, rng, c_base)
    b = args.n_envs

    def per_s(ts: list[float]) -> float:
        return b / float(np.median(ts))

    # Breakdown: each part alone on the chosen env's current states.
    from mavrl_deploy.depth import preprocess_depth_batch
    from sim_bridge.camera.training import render_training_batch

    kb = chosen.batch
    world = kb.env_map[0].world
    parts: dict[str, list[float]] = {"kinematics_collision": [], "render": [], "preprocess": [], "encoder_bf16": [],
                                     "encoder_fp32_nchw": []}
    # CPU seconds (process_time) per part: robust to the shared machine's load; render uses numba's threads.
    for _ in range(10):
        t = time.process_time()
        kb.step(np.zeros((b, 4)))
        parts["kinematics_collision"].append(time.process_time() - t)
        kb.reset_envs(np.flatnonzero(kb.steps > 50))
        t = time.process_time()
        depth_mm = render_training_batch(world, kb.pos, kb.yaw, seed=1, step=0)
        parts["render"].append(time.process_time() - t)
        t = time.process_time()
        img = preprocess_depth_batch(depth_mm, TRAINING_CAMERA)
        parts["preprocess"].append(time.process_time() - t)
        x = kb.x_t()
        t = time.process_time()
        chosen.encoder(img, x)
        parts["encoder_bf16"].append(time.process_time() - t)
        t = time.process_time()
        base.encoder(img, x)
        parts["encoder_fp32_nchw"].append(time.process_time() - t)

    figures: dict[str, float] = {
        "train_env_steps_per_s": per_s(t_chosen),
        "train_env_steps_per_s_baseline_fp32_nchw": per_s(t_base),
        "train_env_speedup_vs_baseline": per_s(t_chosen) / per_s(t_base),
        "train_env_steps_per_s_one_lane": per_s(t_one),
        "train_env_lanes_speedup": per_s(t_chosen) / per_s(t_one),
        # Steps per CPU-second of this process: what the env costs, independent of other processes' load
        # (the wall figure above is what this shared machine gave at the load printed below).
        "train_env_steps_per_cpu_s": b / float(np.median(c_chosen)),
        "train_env_steps_per_cpu_s_baseline_fp32_nchw": b / float(np.median(c_base)),
        "train_env_step_ms_median": float(np.median(t_chosen) * 1e3),
        "train_env_step_ms_p99": float(np.percentile(t_chosen, 99) * 1e3),
    }
    for name, ts in parts.items():
        figures[f"part_{name}_cpu_ms_per_frame_median"] = float(np.median(ts) * 1e3 / b)
    if args.long:
        from stable_baselines3 import PPO

        from mavrl_deploy.learning.actor_critic import MavrlActorCriticPolicy

        n_steps = max(1, 4000 // b)
        model = PPO(MavrlActorCriticPolicy, chosen, learning_rate=1e-4, n_steps=n_steps, batch_size=500, n_epochs=10,
                    gamma=0.99, gae_lambda=0.95, clip_range=0.2, vf_coef=0.2, max_grad_norm=0.5, device="cpu", verbose=0)
        t = time.perf_counter()
        model.learn(total_timesteps=n_steps * b)
        figures["ppo_iteration_s"] = time.perf_counter() - t
        figures["ppo_train_steps_per_s"] = n_steps * b / figures["ppo_iteration_s"]
    meta = {"omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (spin)"),
            "n_envs": b, "torch_threads": args.threads, "lanes": lanes, "steps_per_round": args.steps,
            "rounds": args.rounds, "load_avg_1min": os.getloadavg()[0], "cpu_count": os.cpu_count(),
            "chosen": f"bf16 autocast + channels_last encoder, {lanes} lanes",
            "baseline": "fp32 NCHW encoder, 1 lane", "one_lane": "the chosen encoder in 1 lane"}
    for k, v in figures.items():
        print(f"{k}={v:.3f}")
    print(f"load_avg_1min={meta['load_avg_1min']:.2f}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"figures": figures, "meta": meta}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
