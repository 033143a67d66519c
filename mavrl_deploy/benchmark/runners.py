"""The two ways a benchmark trial is flown, as plain functions a local process pool or a Ray task can call.

- kinematic (`run_map_kinematic`): the training environment (sim_bridge.env.KinematicBatch, paper Eq. 3 at
  0.1 s, the training camera and noise) with the model's torch weights (MODEL/torch, FrozenEncoder in fp32 and
  the deterministic actor, as `mavrl train evaluate`), all trials of one map and stack batched, each drone
  started at the trial's start and yaw and flying to its goal.
- full (`run_trial_full`): the deployment stack as `mavrl_deploy.dryrun.fly_lockstep` flies it — the FlightLoop of
  `mavrl fly` (depth.py on the sim camera's stereo-error depth, the ONNX policy or the reactive planner, the
  MPC, MAVLink over real UDP to the PX4-like sim autopilot and quadrotor dynamics) on a virtual clock, the
  drone booted at the trial's yaw (`fly_lockstep_from`; fly_lockstep itself boots it facing east). The
  trial ends once the avoid phase is over (goal reached, collision, failsafe) or the trial timeout passes;
  take-off is flown, the landing is not (it does not change any metric).

Both return a TrialResult with the same metrics (mavrl_deploy.benchmark.metrics.score_trajectory).
Heavy objects (ONNX sessions, MPC, torch modules) are cached per worker process and stack.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavrl_deploy.benchmark.metrics import TrialMetrics, reference_length_m, score_trajectory
from mavrl_deploy.benchmark.trial import TrialSpec
from mavrl_deploy.records import Phase

_CACHE: dict[tuple, Any] = {}
TRAJ_DT_S = 0.1  # trajectories kept in results at the policy period


@dataclass(frozen=True)
class TrialResult:
    """A trial's spec, metrics, timing and (optionally) its trajectory at 0.1 s (for the plots)."""

    spec: TrialSpec
    mode: str
    metrics: TrialMetrics
    tick_ms_p50: float   # full: the loop's whole tick (policy + MPC + send); kinematic: policy per drone-step
    tick_ms_p99: float
    wall_s: float
    trajectory_enu_m: np.ndarray | None = None  # (n, 3) avoid-phase positions at TRAJ_DT_S
    speed_m_s: np.ndarray | None = None         # (n,) horizontal speed at the same samples
    events: tuple[str, ...] = ()


def _threads() -> None:
    """One thread per worker: the pool is the parallelism (and the machine is shared)."""
    import torch

    torch.set_num_threads(1)


def reference_for(spec: TrialSpec) -> float:
    """A* reference length of a trial: the spec's when set, else computed and cached per (map, start, goal)."""
    if math.isfinite(spec.reference_length_m):
        return spec.reference_length_m
    key = ("ref", spec.map_seed, spec.start_enu_m, spec.goal_enu_m, spec.half_width_m, spec.reference_cell_m)
    if key not in _CACHE:
        _CACHE[key] = reference_length_m(_world(spec.map_seed), spec.start_enu_m, spec.goal_enu_m, spec.half_width_m,
                                         spec.reference_cell_m)
    return _CACHE[key]


def _world(seed: int):
    key = ("world", seed)
    if key not in _CACHE:
        from sim_bridge.world.generator import generate_world

        _CACHE[key] = generate_world(int(seed))
    return _CACHE[key]


def _downsample(t: np.ndarray, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from mavrl_deploy.benchmark.metrics import resample

    if len(t) < 2:
        return p.copy(), np.linalg.norm(v[:, :2], axis=1)
    pr = resample(t, p, TRAJ_DT_S)
    vr = resample(t, v[:, :2], TRAJ_DT_S)
    return pr, np.linalg.norm(vr, axis=1)


# --- kinematic -------------------------------------------------------------------------------------


def _kinematic_stack(stack) -> tuple[Any, Any, Any]:
    key = ("kin", stack.name, stack.kind, stack.model_dir)
    if key not in _CACHE:
        if stack.kind == "reactive":
            from mavrl_deploy.benchmark.reactive import ReactiveConfig

            _CACHE[key] = (None, None, ReactiveConfig())
        else:
            from mavrl_deploy.learning.checkpoint import load_checkpoint

            d = Path(stack.model_dir)
            ck = d / "torch" if (d / "torch" / "config.json").is_file() else d
            vae, memory, actor, _ = load_checkpoint(ck)
            _CACHE[key] = (vae, memory, actor)
    return _CACHE[key]


def run_map_kinematic(specs: list[TrialSpec], keep_trajectory: bool = True) -> list[TrialResult]:
    """All trials of one map and one stack in one KinematicBatch; one TrialResult per spec, in order."""
    import torch

    from mavrl_deploy.learning.actor_critic import ACT_MAX
    from mavrl_deploy.learning.encoder import FrozenEncoder
    from sim_bridge.env import COLLIDED, EXCEEDED, EnvConfig, KinematicBatch, make_map_info

    if not specs:
        return []
    s0 = specs[0]
    if any(s.map_seed != s0.map_seed or s.stack != s0.stack for s in specs):
        raise ValueError("run_map_kinematic: all specs must share one map and one stack")
    _threads()
    t_wall = time.monotonic()
    world = _world(s0.map_seed)
    timeout_s = max(s.timeout_s for s in specs)
    # The env's own arrival test (0.4 m on every axis) is switched off: the benchmark's (0.8 m horizontal) is applied here.
    env_cfg = EnvConfig(max_episode_s=timeout_s + 1.0, arrive_tol_m=0.0)
    n = len(specs)
    key = ("mapinfo", s0.map_seed)
    if key not in _CACHE:
        _CACHE[key] = make_map_info(world, env_cfg, s0.map_seed)
    batch = KinematicBatch(n, _CACHE[key], env_cfg, seed=s0.map_seed)
    for i, s in enumerate(specs):
        batch.pos[i] = s.start_enu_m
        batch.goal[i] = s.goal_enu_m
        batch.yaw[i] = s.start_yaw_enu_rad
        batch.vel[i] = 0.0
        batch.ep_start_goal_dist[i] = float(np.linalg.norm(np.subtract(s.goal_enu_m, s.start_enu_m)[:2]))
    vae, memory, actor = _kinematic_stack(s0.stack)
    reactive = s0.stack.kind == "reactive"
    if reactive:
        from mavrl_deploy.benchmark.reactive import ReactivePlanner

        planners = [ReactivePlanner(actor) for _ in range(n)]
        encoder = None
    else:
        encoder = FrozenEncoder(vae, memory, n)
    act_max = np.asarray(ACT_MAX)
    traj_p = [[batch.pos[i].copy()] for i in range(n)]
    traj_v = [[np.zeros(3)] for i in range(n)]
    end_reason: list[str | None] = [None] * n
    collision_at: list[int | None] = [None] * n
    done = np.zeros(n, dtype=bool)
    policy_ms: list[float] = []
    max_steps = int(round(timeout_s / env_cfg.dt_s))
    from mavrl_deploy.benchmark.metrics import first_goal_index

    for step in range(max_steps):
        x_t = batch.x_t()
        images = batch.render()
        t0 = time.perf_counter()
        if reactive:
            act = np.zeros((n, 4))
            for i in range(n):
                if not done[i]:
                    a, r = planners[i].act(images[i], x_t[i])
                    act[i] = np.concatenate([a, [r]]) / act_max
        else:
            with torch.inference_mode():
                z = encoder(images, x_t)
                act = actor(torch.from_numpy(np.concatenate([z, x_t], axis=1))).numpy()
        policy_ms.append((time.perf_counter() - t0) * 1e3 / n)
        act[done] = 0.0
        res = batch.step(act)
        vel_world = _heading_to_world(batch.vel, batch.yaw)
        for i in np.flatnonzero(~done):
            traj_p[i].append(batch.pos[i].copy())
            traj_v[i].append(vel_world[i])
            k = len(traj_p[i]) - 1
            if res["outcome"][i] == COLLIDED:
                collision_at[i], end_reason[i] = k, "collision"
            elif first_goal_index(np.array(traj_p[i][-2:]), specs[i].goal_enu_m, specs[i].goal_tolerance_m) is not None:
                end_reason[i] = "success"
            elif res["outcome"][i] == EXCEEDED:
                end_reason[i] = "exceed"
            elif (step + 1) * env_cfg.dt_s >= specs[i].timeout_s - 1e-9:
                end_reason[i] = "timeout"
            done[i] = end_reason[i] is not None
        if done.all():
            break
    out = []
    wall = time.monotonic() - t_wall
    p50, p99 = (float(np.percentile(policy_ms, q)) for q in (50, 99)) if policy_ms else (math.nan, math.nan)
    for i, s in enumerate(specs):
        p, v = np.array(traj_p[i]), np.array(traj_v[i])
        t = np.arange(len(p)) * env_cfg.dt_s
        m = score_trajectory(t, p, v, s.goal_enu_m, s.start_enu_m, reference_for(s), collision_at[i],
                             end_reason[i] or "timeout", s.goal_tolerance_m)
        out.append(TrialResult(s, "kinematic", m, p50, p99, wall / n, p if keep_trajectory else None,
                               np.linalg.norm(v[:, :2], axis=1) if keep_trajectory else None))
    return out


def _heading_to_world(vel_heading: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * vel_heading[:, 0] - s * vel_heading[:, 1], s * vel_heading[:, 0] + c * vel_heading[:, 1],
                            vel_heading[:, 2]])


# --- full --------------------------------------------------------------------------------------------


class _EndTrial(Exception):
    """Raised from the lockstep hook once the avoid phase is over: ends fly_lockstep without flying the landing."""


def _bench_drone_config(path: str = ""):
    """The sim drone's calibration (calibration/sim.toml, or `path`) with the MCAP depth and reconstruction streams
    off (logging only; control unchanged)."""
    key = ("cfg", path)
    if key not in _CACHE:
        from mavrl_deploy.config import load_drone_config, load_sim_config

        cfg = load_drone_config(path) if path else load_sim_config()
        _CACHE[key] = dataclasses.replace(cfg, logging=dataclasses.replace(cfg.logging, depth_rate_hz=0.0, recon_rate_hz=0.0))
    return _CACHE[key]


def _full_stack(stack, cfg) -> tuple[Any, Any]:
    key = ("full", stack.name, stack.kind, stack.model_dir, id(cfg))  # cfg is cached per file: a stable id
    if key not in _CACHE:
        from mavrl_deploy.mpc.controller import AccelMpc

        if stack.kind == "reactive":
            from mavrl_deploy.benchmark.reactive import ReactivePolicy

            policy = ReactivePolicy()
        else:
            from mavrl_deploy.dryrun import resolve_model
            from mavrl_deploy.policy import OnnxPolicy

            policy = OnnxPolicy.load(resolve_model(stack.model_dir), cfg.policy)
        _CACHE[key] = (policy, AccelMpc(cfg.airframe, cfg.mpc))
    return _CACHE[key]


def fly_lockstep_from(cfg, world, goal_enu_m, policy, mpc, log_path: Path, start_yaw_enu_rad: float, hook,
                      max_sim_s: float):  # -> FlightResult
    """`dryrun.fly_lockstep` (LockstepSim over real UDP, LockstepClock, MavlinkLink, LockstepDepthSource,
    FlightLogWriter, FlightLoop) with the sim drone booted at a given yaw and no settling after the loop;
    `hook(loop, sim, t_s)` runs after every sim step."""
    from mavrl_deploy.dryrun import fly_lockstep

    return fly_lockstep(cfg, world, goal_enu_m, policy, mpc, log_path, hooks=(hook,), max_sim_s=max_sim_s, settle_s=0.0,
                        start_yaw_enu_rad=start_yaw_enu_rad, log_kind="bench").result


# A trial flies on through these phases. BRAKE is one of them: the supervisor resumes avoiding once the fault
# clears (the proximity guard's brakes are part of flying in clutter); one that does not clear lands (LAND).
FLYING_PHASES = frozenset({Phase.PREFLIGHT, Phase.ARM, Phase.TAKEOFF, Phase.AVOID, Phase.BRAKE})


def phase_end(phase: Phase) -> str | None:
    """How a full-mode trial ends in this flight phase: None while it flies on, else 'failsafe:PHASE'."""
    return None if phase in FLYING_PHASES else f"failsafe:{phase.value}"


def run_trial_full(spec: TrialSpec, keep_trajectory: bool = True) -> TrialResult:
    """One trial through the deployment stack in lockstep (see the module docstring)."""
    from sim_bridge.world.sdf import distance_to_obstacles

    _threads()
    t_wall = time.monotonic()
    cfg = _bench_drone_config(spec.drone_config)
    world = _world(spec.map_seed)
    policy, mpc = _full_stack(spec.stack, cfg)
    if np.linalg.norm(np.subtract(spec.start_enu_m, world.start_enu_m)[:2]) > 1e-6:
        raise ValueError(f"trial map {spec.map_seed} #{spec.trial}: the full mode boots the sim drone at the world's start "
                         f"{tuple(world.start_enu_m)} (as `mavrl dry-run` does); got start {spec.start_enu_m}")
    state: dict[str, Any] = {"t_avoid": None, "collided_t": None, "end": None}
    truth_t: list[float] = []
    truth_p: list[np.ndarray] = []
    truth_v: list[np.ndarray] = []
    radius = cfg.airframe.radius_m
    goal = np.asarray(spec.goal_enu_m, dtype=float)

    def hook(loop, sim, t_s: float) -> None:
        # The metrics use the simulator's true state (not the estimate), sampled after every sim step.
        state["loop"] = loop
        phase = loop.phase
        if phase == Phase.AVOID and state["t_avoid"] is None:
            state["t_avoid"] = t_s
        if sim.crash is not None:
            state["end"] = "crash"
            state["collided_t"] = t_s
        elif state["t_avoid"] is not None:
            st = sim.state
            p = np.array(st.pos_enu_m, dtype=float)
            truth_t.append(t_s)
            truth_p.append(p)
            truth_v.append(np.array(st.vel_enu_m_s, dtype=float))
            if p[2] > 0.3 and float(distance_to_obstacles(world, p[None, :])[0]) < radius:
                state["collided_t"], state["end"] = t_s, "collision"
            elif np.hypot(*(p[:2] - goal[:2])) <= spec.goal_tolerance_m:
                state["end"] = "goal"
            elif phase_end(phase) is not None:
                state["end"] = phase_end(phase)
            elif t_s - state["t_avoid"] > spec.timeout_s:
                state["end"] = "timeout"
        elif phase_end(phase) is not None:
            state["end"] = phase_end(phase)
        if state["end"] is not None:
            raise _EndTrial(state["end"])

    with tempfile.TemporaryDirectory(prefix="mavrl-bench-") as tmp:
        try:
            result = fly_lockstep_from(cfg, world, goal, policy, mpc, Path(tmp) / "flight.mcap", spec.start_yaw_enu_rad,
                                       hook, max_sim_s=spec.timeout_s + 60.0)
        except _EndTrial:
            result = state["loop"].result()
    if truth_t:
        ta, pa, va = np.asarray(truth_t), np.asarray(truth_p), np.asarray(truth_v)
    else:  # never reached the avoid phase (a preflight / take-off failure)
        ta, pa, va = np.zeros(1), np.asarray([spec.start_enu_m], dtype=float), np.zeros((1, 3))
    collision_idx = None
    if state["end"] in ("collision", "crash"):
        collision_idx = int(min(np.searchsorted(ta, state["collided_t"]), len(ta) - 1))
    reason = "timeout" if state["end"] in (None, "timeout", "goal") else str(state["end"])
    if state["end"] is None and result.stats.tick_errors:
        # The loop gave up on repeated tick exceptions (a bug, logged by flight/loop.py): not a navigation outcome.
        reason = "loop_error"
    m = score_trajectory(ta, pa, va, goal, spec.start_enu_m, reference_for(spec), collision_idx, reason, spec.goal_tolerance_m)
    st = result.stats
    traj, speed = _downsample(ta, pa, va) if keep_trajectory else (None, None)
    return TrialResult(spec, "full", m, float(st.avoid_tick_ms_p50), float(st.avoid_tick_ms_p99), time.monotonic() - t_wall,
                       traj, speed, tuple(str(e) for e in result.events))


def worker_init() -> None:
    """Process-pool initializer: idle OpenMP threads sleep (the numba camera and torch share one core each)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
