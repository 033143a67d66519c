"""Evaluation over seeded maps the training never saw: success, collision, timeout, speed and AGV per complexity group.

Groups are Poisson-radius ranges (sparse r = 10-12 m, dense r = 3.0-5.4 m by default); each group uses
`maps_per_group` maps (seeds from 10^6, radii spread evenly over the range) with an equal share of its
episodes, every drone flying one episode with the deterministic policy (tanh of the mean). Success = the
env's arrival (within 0.4 m of the goal on every axis) without collision. Speed = path length / flight
time per episode, averaged over all episodes of the group. AGV (AvoidBench) needs the A* reference path;
sim_bridge.world has none yet, so `agv_straight_m_s` uses the straight start-goal distance (a lower bound
of AGV) over successful episodes. TRAV is the 1 m-grid figure (sim_bridge.world.trav.traversability).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mavrl_deploy.learning import maps
from mavrl_deploy.learning.checkpoint import load_checkpoint
from mavrl_deploy.learning.runio import LOG, write_json
from mavrl_deploy.learning.train_config import EvalConfig
from sim_bridge.env import EnvConfig, KinematicBatch, MavrlVecEnv, make_map_info


def _fly_map(vae: Any, memory: Any, actor: Any, map_info: Any, n_episodes: int, seed: int, env_cfg: EnvConfig) -> list[dict]:
    from mavrl_deploy.learning.encoder import FrozenEncoder

    batch = KinematicBatch(n_episodes, map_info, env_cfg, seed=seed)
    env = MavrlVecEnv(batch, FrozenEncoder(vae, memory, n_episodes))
    obs = env.reset()
    results: list[dict | None] = [None] * n_episodes
    while any(r is None for r in results):
        with torch.inference_mode():
            act = actor(torch.from_numpy(obs)).numpy()
        obs, _, done, infos = env.step(act)
        for i in np.flatnonzero(done):
            if results[i] is None:
                info = infos[i]
                t_s = info["episode"]["l"] * env_cfg.dt_s
                results[i] = {"outcome": info["outcome"], "time_s": t_s, "path_m": info["path_m"],
                              "speed_m_s": info["path_m"] / max(t_s, 1e-9), "start_goal_m": info["start_goal_m"],
                              "map_seed": map_info.map_id}
    return [r for r in results if r is not None]


def _summarise(eps: list[dict], trav: list[float]) -> dict[str, float]:
    n = len(eps)

    def rate(name: str) -> float:
        return sum(e["outcome"] == name for e in eps) / n if n else float("nan")

    succ = [e for e in eps if e["outcome"] == "arrived"]
    return {
        "episodes": n, "success": rate("arrived"), "collision": rate("collision"), "timeout": rate("timeout"),
        "exceed": rate("exceed"),
        "speed_m_s": float(np.mean([e["speed_m_s"] for e in eps])) if eps else float("nan"),
        "speed_success_m_s": float(np.mean([e["speed_m_s"] for e in succ])) if succ else float("nan"),
        "agv_straight_m_s": float(np.mean([e["start_goal_m"] / e["time_s"] for e in succ])) if succ else float("nan"),
        "trav_m": float(np.mean(trav)) if trav else float("nan"),
    }


def evaluate_checkpoint(ckpt_dir: Path, cfg: EvalConfig, out_dir: Path | None = None,
                        env_cfg: EnvConfig | None = None, threads: int = 1) -> dict[str, Any]:
    """Fly the checkpoint on every group; print the table and the name=value lines; save eval.json / eval.md in out_dir."""
    torch.set_num_threads(threads)
    env_cfg = env_cfg or EnvConfig(max_episode_s=cfg.max_episode_s)
    vae, memory, actor, ck = load_checkpoint(ckpt_dir)
    from sim_bridge.world.generator import generate_world
    from sim_bridge.world.trav import traversability

    t0 = time.monotonic()
    per_map = math.ceil(cfg.episodes_per_group / cfg.maps_per_group)
    groups: dict[str, dict[str, float]] = {}
    all_eps: list[dict] = []
    for gi, (name, lo, hi) in enumerate(cfg.groups):
        eps: list[dict] = []
        travs: list[float] = []
        for j in range(cfg.maps_per_group):
            seed = maps.EVAL_SEED_BASE + cfg.seed - 1_000_000 + 10_000 * gi + j
            radius = lo + (hi - lo) * (j + 0.5) / cfg.maps_per_group
            world = generate_world(seed, poisson_radius_m=radius)
            trav = float(traversability(world).trav_m)
            m = make_map_info(world, env_cfg, seed, trav_m=trav)
            got = _fly_map(vae, memory, actor, m, per_map, seed, env_cfg)
            for e in got:
                e.update(group=name, radius_m=radius, trav_m=trav)
            eps += got
            travs.append(trav)
        groups[name] = _summarise(eps, travs)
        all_eps += eps
    # Per TRAV bin as well (AvoidBench reports by traversability).
    bins = [(3.0, 5.0), (5.0, 7.0), (7.0, 9.0), (9.0, 13.0), (13.0, math.inf)]
    by_trav = {}
    for lo, hi in bins:
        sel = [e for e in all_eps if lo <= e["trav_m"] < hi]
        if sel:
            by_trav[f"trav_{lo:g}-{hi:g}"] = _summarise(sel, [e["trav_m"] for e in sel])
    training = ck.get("training", {})
    result = {"checkpoint": checkpoint_name(ckpt_dir), "num_timesteps": training.get("num_timesteps"),
              "imitation_steps": training.get("imitation_steps"),
              "groups": groups, "by_trav": by_trav, "config": {"episodes_per_group": cfg.episodes_per_group,
                                                                "maps_per_group": cfg.maps_per_group, "seed": cfg.seed,
                                                                "groups": [list(g) for g in cfg.groups]},
              "wall_s": time.monotonic() - t0}
    lines = format_eval(result)
    for line in lines:
        print(line)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_json(out_dir / "eval.json", result)
        title = f"Evaluation of {result['checkpoint']} ({training_budget(training)}) on unseen seeded maps"
        (out_dir / "eval.md").write_text(title + "\n\n" + "\n".join(lines) + "\n")
        LOG.info("evaluate: wrote %s and %s", out_dir / "eval.json", out_dir / "eval.md")
    return result


def checkpoint_name(ckpt_dir: Path) -> str:
    """The checkpoint as its last three path parts (RUN/STAGE/ckpt): what the table and the model card name, never
    an absolute path of the machine that evaluated it."""
    return "/".join(Path(ckpt_dir).resolve().parts[-3:])


def training_budget(training: dict[str, Any]) -> str:
    """What the checkpoint's training cost: PPO steps, or DAgger rounds and steps for an imitation checkpoint."""
    if training.get("stage") == "imitation":
        return f"{int(training.get('round', 0)) + 1} DAgger rounds, {training.get('imitation_steps')} imitation steps"
    return f"{training.get('num_timesteps')} PPO steps"


def format_eval(result: dict[str, Any]) -> list[str]:
    """The table (per group and per TRAV bin) and one name=value line per headline figure."""
    head = "| group | episodes | TRAV m | success | collision | timeout | exceed | speed m/s | speed (success) m/s | AGV* m/s |"
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|"]
    for name, g in list(result["groups"].items()) + list(result["by_trav"].items()):
        lines.append(f"| {name} | {g['episodes']} | {g['trav_m']:.1f} | {g['success']:.2f} | {g['collision']:.2f} | "
                     f"{g['timeout']:.2f} | {g['exceed']:.2f} | {g['speed_m_s']:.2f} | {g['speed_success_m_s']:.2f} | "
                     f"{g['agv_straight_m_s']:.2f} |")
    lines.append("AGV* = straight start-goal distance / mission time over successful episodes (a lower bound of AvoidBench AGV).")
    for name, g in result["groups"].items():
        lines.append(f"success_{name}={g['success']:.3f}")
        lines.append(f"collision_{name}={g['collision']:.3f}")
        lines.append(f"timeout_{name}={g['timeout']:.3f}")
        lines.append(f"speed_{name}_m_s={g['speed_m_s']:.3f}")
        lines.append(f"agv_straight_{name}_m_s={g['agv_straight_m_s']:.3f}")
    return lines
