"""Stage 5a (our recipe): the actor warm-started by imitation of the privileged expert, DAgger-style.

PPO from a random actor spends millions of steps finding what a map-aware planner already knows. Here the
student (the PPO actor's MLP on [z_t, x_t], VAE and LSTM frozen as in stage 5) first learns the expert's
action (learning.expert) by regression, the way Agile Autonomy trained its student:
- round 0 is behaviour cloning: the expert flies every episode and every visited state is labelled;
- from round 1 on an episode is flown by the expert with probability beta (decaying linearly to 0), by the
  student otherwise, and every visited state is labelled by the expert (DAgger): the student learns to
  recover from the states its own mistakes lead to;
- after each round the student is trained on all labelled states so far (the newest `max_samples`).
Maps: a new seeded map every `steps_per_map` env steps, Poisson radius U(radius_m), from their own seed range; the
last `dense_rounds` rounds draw from U(dense_radius_m) instead (where the student still collides most).

Resumable: every round writes actor.pt, the round's samples (samples_RR.npz, observations as float16),
state.json, a progress.csv row, and ckpt/ (a full checkpoint that `mavrl train evaluate` flies). Stage 5 then
starts PPO from this actor (ppo_stage.warm_start_from_imitation).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mavrl_deploy.learning import maps
from mavrl_deploy.learning.actor_critic import DeterministicActor
from mavrl_deploy.learning.checkpoint import save_checkpoint
from mavrl_deploy.learning.expert import Expert, ExpertConfig
from mavrl_deploy.learning.runio import LOG, append_csv, mark_done, plot_curves, read_json, write_json
from mavrl_deploy.learning.train_config import ImitationConfig, TrainConfig, to_dict
from sim_bridge.env import EnvConfig

STAGE_DIR = "stage5a_imitation"
IMITATION_SEED_BASE = 400_000  # disjoint from stage 1 (1e5), collection (2e5), stage 5 (3e5) and evaluation (1e6)
CURVE_KEYS = ["student_success", "expert_success", "student_speed_m_s", "loss", "samples"]


def beta_for_round(round_index: int, ic: ImitationConfig) -> float:
    """Share of episodes the expert flies in a round: 1 in round 0 (cloning), then linear to 0 at decay_rounds."""
    if round_index == 0:
        return 1.0
    return float(max(0.0, 1.0 - round_index / max(ic.beta_decay_rounds, 1)))


def round_radius_m(round_index: int, ic: ImitationConfig) -> tuple[float, float]:
    """The Poisson radius range a round draws its maps from: the last dense_rounds rounds the dense one."""
    return tuple(ic.dense_radius_m) if round_index >= ic.rounds - ic.dense_rounds else tuple(ic.radius_m)


def action_loss(pred_unit: torch.Tensor, label_unit: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted mean squared error between the student's tanh-mean and the expert's unit action."""
    return (((pred_unit - label_unit) ** 2) * weights).mean()


def fit_actor(actor: DeterministicActor, obs: np.ndarray, labels: np.ndarray, ic: ImitationConfig, seed: int) -> float:
    """ic.epochs passes of minibatch Adam over (obs, labels); returns the last epoch's mean loss."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(actor.parameters(), lr=ic.learning_rate)
    x_all = torch.from_numpy(obs)
    # Labels at the box edge would need an infinite pre-tanh value; keep them just inside.
    y_all = torch.from_numpy(np.clip(labels, -0.98, 0.98).astype(np.float32))
    w = torch.tensor(ic.action_weights, dtype=torch.float32)
    actor.train()
    last = float("nan")
    for _ in range(ic.epochs):
        perm = torch.randperm(len(x_all), generator=gen)
        total, n = 0.0, 0
        for k in range(0, len(perm), ic.batch_size):
            idx = perm[k:k + ic.batch_size]
            loss = action_loss(actor(x_all[idx].float()), y_all[idx], w)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            n += len(idx)
        last = total / max(n, 1)
    actor.eval()
    return last


def _load_samples(stage_dir: Path, rounds: int, max_samples: int) -> tuple[np.ndarray, np.ndarray]:
    obs, lab = [], []
    for r in range(rounds):
        with np.load(stage_dir / f"samples_{r:02d}.npz") as f:
            obs.append(f["obs"])
            lab.append(f["labels"])
    o, a = np.concatenate(obs), np.concatenate(lab)
    return o[-max_samples:], a[-max_samples:]


def collect_round(env: Any, actor: DeterministicActor, expert: Expert, beta: float, n_steps: int, steps_per_map: int,
                  map_at: Any, rng: np.random.Generator, bar: tqdm) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """n_steps steps of every env: expert-labelled observations (float16) and the round's episode statistics."""
    n = env.num_envs
    obs = env.reset()
    by_expert = rng.random(n) < beta
    obs_out = np.empty((n_steps * n, obs.shape[1]), dtype=np.float16)
    lab_out = np.empty((n_steps * n, 4), dtype=np.float32)
    ends: dict[bool, list[tuple[bool, float]]] = {True: [], False: []}
    for t in range(n_steps):
        if t % steps_per_map == 0:
            env.batch.set_world(map_at(t // steps_per_map))
        labels = expert.act(env.batch)
        with torch.inference_mode():
            student = actor(torch.from_numpy(obs)).numpy()
        act = np.where(by_expert[:, None], labels, student).astype(np.float32)
        obs_out[t * n:(t + 1) * n] = obs
        lab_out[t * n:(t + 1) * n] = labels
        obs, _, done, infos = env.step(act)
        for i in np.flatnonzero(done):
            info = infos[i]
            speed = info["path_m"] / max(info["episode"]["l"] * 0.1, 1e-9)
            ends[bool(by_expert[i])].append((info["outcome"] == "arrived", speed))
            by_expert[i] = rng.random() < beta
        bar.update(n)

    def rate(who: bool) -> float:
        return float(np.mean([e[0] for e in ends[who]])) if ends[who] else float("nan")

    student_speeds = [e[1] for e in ends[False] if e[0]]
    stats = {"student_episodes": len(ends[False]), "expert_episodes": len(ends[True]),
             "student_success": rate(False), "expert_success": rate(True),
             "student_speed_m_s": float(np.mean(student_speeds)) if student_speeds else float("nan")}
    return obs_out, lab_out, stats


def run_imitation(run_dir: Path, cfg: TrainConfig, resume: bool = True) -> dict[str, Any]:
    """All rounds of ImitationConfig (those done are skipped on resume); returns the stage summary."""
    from mavrl_deploy.learning.stages import load_trained_memory, load_trained_vae, make_vec_env

    ic = cfg.imitation
    stage_dir = run_dir / STAGE_DIR
    state = read_json(stage_dir / "state.json", {}) if resume else {}
    if (stage_dir / "state.json").exists() and not resume:
        raise FileExistsError(f"{stage_dir}: an imitation run exists; pass --resume to continue it")
    stage_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed + 29)
    vae, memory = load_trained_vae(run_dir), load_trained_memory(run_dir)
    actor = DeterministicActor()
    done_rounds = int(state.get("rounds_done", 0))
    if done_rounds:
        actor.load_state_dict(torch.load(stage_dir / "actor.pt", map_location="cpu", weights_only=True))
        LOG.info("imitation: resumed after round %d", done_rounds)
    if done_rounds < ic.rounds and (stage_dir / "DONE").exists():
        (stage_dir / "DONE").unlink()  # extended (--imitation-rounds): unfinished again until its last round
    env_cfg = EnvConfig()
    expert = Expert(ExpertConfig(v_min_m_s=ic.expert_v_min_m_s, v_max_m_s=ic.expert_v_max_m_s))
    base = IMITATION_SEED_BASE + 50_000 * cfg.seed
    steps_per_round = ic.steps_per_round // ic.n_envs
    maps_per_round = math.ceil(steps_per_round / ic.steps_per_map)

    def map_for(round_index: int):  # noqa: ANN202 - the round's map getter
        def get(k: int):  # noqa: ANN202 - MapInfo
            idx = round_index * maps_per_round + k
            u = np.random.default_rng([cfg.seed, idx, 7]).uniform()
            lo, hi = round_radius_m(round_index, ic)
            radius = None if u < ic.free_map_share else lo + (hi - lo) * (u - ic.free_map_share) / (1 - ic.free_map_share)
            return maps.make_map(base + idx, radius, env_cfg, map_id=base + idx)
        return get

    t0 = time.monotonic()
    total = ic.rounds * steps_per_round * ic.n_envs
    bar = tqdm(total=total, initial=done_rounds * steps_per_round * ic.n_envs, unit="step", desc="imitation",
               dynamic_ncols=True, mininterval=5.0)
    env = None
    try:
        for r in range(done_rounds, ic.rounds):
            first = map_for(r)(0)
            if env is None:
                env = make_vec_env(vae, memory, first, ic.n_envs, cfg.seed + 1000 * r, env_cfg,
                                   precision=cfg.encoder_precision, lanes=cfg.env_lanes)
            beta = beta_for_round(r, ic)
            rng = np.random.default_rng([cfg.seed, r, 11])
            t_round = time.monotonic()
            obs, labels, stats = collect_round(env, actor, expert, beta, steps_per_round, ic.steps_per_map, map_for(r),
                                               rng, bar)
            np.savez(stage_dir / f"samples_{r:02d}.npz", obs=obs, labels=labels)
            all_obs, all_lab = _load_samples(stage_dir, r + 1, ic.max_samples)
            loss = fit_actor(actor, all_obs.astype(np.float32), all_lab, ic, seed=cfg.seed + r)
            torch.save(actor.state_dict(), stage_dir / "actor.tmp.pt")
            (stage_dir / "actor.tmp.pt").replace(stage_dir / "actor.pt")
            row = {"round": r, "beta": beta, "samples": len(all_obs), "loss": loss, "wall_s": time.monotonic() - t_round,
                   **stats}
            append_csv(stage_dir / "progress.csv", row)
            save_checkpoint(stage_dir / "ckpt", vae, memory, actor,
                            {"training": {"stage": "imitation", "round": r, "imitation_steps": (r + 1) * ic.steps_per_round,
                                          "config": to_dict(cfg), "env": to_dict(env_cfg)}})
            write_json(stage_dir / "state.json", {"rounds_done": r + 1, "rounds": ic.rounds})
            LOG.info("imitation round %d/%d: beta %.2f, student success %.2f (%d episodes, %.2f m/s), expert %.2f (%d), "
                     "%d samples, loss %.4f, %.0f s", r + 1, ic.rounds, beta, stats["student_success"],
                     stats["student_episodes"], stats["student_speed_m_s"], stats["expert_success"],
                     stats["expert_episodes"], len(all_obs), loss, row["wall_s"])
            plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "round", CURVE_KEYS,
                        f"{STAGE_DIR}: DAgger rounds")
    finally:
        bar.close()
        if env is not None:
            env.close()
    summary = {"rounds": ic.rounds, "wall_s": time.monotonic() - t0, "checkpoint": str(stage_dir / "ckpt")}
    if int(read_json(stage_dir / "state.json", {}).get("rounds_done", 0)) >= ic.rounds:
        mark_done(stage_dir, summary)
    return summary


def load_imitation_actor(run_dir: Path) -> DeterministicActor:
    path = run_dir / STAGE_DIR / "actor.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; run the imitation stage (`mavrl train imitation`) first")
    actor = DeterministicActor()
    actor.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return actor.eval()

