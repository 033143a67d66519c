"""What a benchmark trial is: seeded maps grouped by Poisson radius (AvoidBench outdoor), goals, stacks, replay command.

Maps are `sim_bridge.world.generator.generate_world(seed)` with the radius the seed itself draws (r = 2.1 + 3.2u,
AvoidBench's outdoor task), so `mavrl dry-run --world SEED --goal E N U` rebuilds the exact map of any
trial. The benchmark scans seeds upward from `seed_base` (far from every training and evaluation seed range)
and puts each map in one of `groups` equal radius bins over 2.1-5.3 m until every bin has `maps` maps;
denser maps have lower TRAV. Every trial starts at the map's start (where the simulated drone is booted,
as in a dry run) facing the goal (BenchConfig.start_yaw "goal"; "east" = yaw 0, the boot yaw of
`mavrl dry-run`, which has no start-yaw option yet, so a replay of a "goal" trial differs in its first
seconds); trial 0 flies to the map's own goal, trial k > 0
to a goal drawn in the same goal strip with the same 1.3 m clearance, seeded by (map seed, k).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SEED_BASE = 5_000_000  # training maps use 1e5-4e5 + 5e4 x seed, the training evaluation 1e6 + ...: disjoint
RADIUS_RANGE_M = (2.1, 5.3)  # AvoidBench outdoor task: r = 2.1 + 3.2 u


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run."""

    mode: str = "kinematic"  # "kinematic" (the training env, torch weights) or "full" (the deployment stack in lockstep)
    groups: int = 6  # radius bins over radius_range_m (AvoidBench: six complexity groups)
    maps: int = 1  # maps per group
    trials: int = 5  # trials (goals) per map
    radius_range_m: tuple[float, float] = RADIUS_RANGE_M
    seed_base: int = SEED_BASE
    timeout_s: float = 60.0  # avoid-phase limit per trial (2x the ~30 m start-goal distance at 1 m/s)
    goal_tolerance_m: float = 0.8  # horizontal distance that counts as arrived (AvoidBench, flight.goal_tolerance_m)
    reference_cell_m: float = 0.15  # A* grid (AvoidBench's point-cloud resolution)
    half_width_m: float = 0.2  # the drone's half-width inflated into the A* grid (calibration airframe.radius_m)
    permutations: int = 10_000  # paper §V: permutation test with 10,000 permutations
    start_yaw: str = "goal"  # "goal": boot facing the goal (training's start yaw is the bearing + U(+-45 deg));
    # "east": yaw 0, the sim's boot yaw in `mavrl dry-run` (the take-off keeps it, so the avoid phase starts up to
    # 180 deg off the goal bearing, outside what the policy was trained on)
    workers: int = 0  # local processes; 0 = os.cpu_count()
    drone_config: str = ""  # full mode: calibration file of the simulated drone ("" = calibration/sim.toml)

    def __post_init__(self) -> None:
        if self.mode not in ("kinematic", "full"):
            raise ValueError(f"bench: mode {self.mode!r}; expected 'kinematic' or 'full'")
        for name in ("groups", "maps", "trials", "permutations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"bench: {name} = {getattr(self, name)}; expected >= 1")
        lo, hi = self.radius_range_m
        if not 0.3 < lo < hi:
            raise ValueError(f"bench: radius_range_m = {self.radius_range_m}; expected 0.3 < low < high")
        if self.start_yaw not in ("goal", "east"):
            raise ValueError(f"bench: start_yaw {self.start_yaw!r}; expected 'goal' or 'east'")
        if self.timeout_s <= 0 or self.goal_tolerance_m <= 0 or not 0.05 <= self.reference_cell_m <= 1.0:
            raise ValueError("bench: timeout_s and goal_tolerance_m must be > 0 and reference_cell_m within 0.05-1.0 m")


@dataclass(frozen=True)
class StackSpec:
    """A navigation stack under test: a MAVRL model folder (ONNX in full mode, its torch/ weights in kinematic
    mode) or the reactive baseline (kind "reactive", model_dir empty)."""

    name: str
    kind: str  # "mavrl" or "reactive"
    model_dir: str = ""
    note: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("mavrl", "reactive"):
            raise ValueError(f"stack {self.name!r}: kind {self.kind!r}; expected 'mavrl' or 'reactive'")
        if self.kind == "mavrl" and not self.model_dir:
            raise ValueError(f"stack {self.name!r}: a MAVRL stack needs model_dir")


@dataclass(frozen=True)
class MapSpec:
    """A seeded map and its radius group."""

    seed: int
    radius_m: float
    group: int
    group_label: str


@dataclass(frozen=True)
class TrialSpec:
    """Everything a trial needs, plain data (it travels to worker processes and Ray tasks)."""

    stack: StackSpec
    map_seed: int
    radius_m: float
    group: int
    group_label: str
    trial: int
    start_enu_m: tuple[float, float, float]
    goal_enu_m: tuple[float, float, float]
    start_yaw_enu_rad: float
    timeout_s: float
    goal_tolerance_m: float
    reference_cell_m: float
    half_width_m: float
    reference_length_m: float = math.nan  # A* reference (metrics.reference_length_m); nan = computed by the runner
    drone_config: str = ""  # full mode: calibration file of the simulated drone ("" = calibration/sim.toml)

    def replay_command(self) -> str:
        """The dry run of this trial's map and goal (it boots facing east: start yaw 0)."""
        g = self.goal_enu_m
        model = self.stack.model_dir or "models/default"
        return f"mavrl dry-run --world {self.map_seed} --goal {g[0]:.3f} {g[1]:.3f} {g[2]:.3f} --model {model}"


def seed_radius_m(seed: int) -> float:
    """The Poisson radius generate_world(seed) draws (its first uniform: r = base + span u; the WorldConfig default)."""
    from sim_bridge.world.model import WorldConfig

    wc = WorldConfig()
    u = np.random.default_rng(seed).uniform()
    return float(wc.poisson_radius_base_m + wc.poisson_radius_span_m * u)


def group_labels(cfg: BenchConfig) -> list[str]:
    lo, hi = cfg.radius_range_m
    edges = np.linspace(lo, hi, cfg.groups + 1)
    return [f"r{edges[k]:.2f}-{edges[k + 1]:.2f}" for k in range(cfg.groups)]


def select_maps(cfg: BenchConfig, max_scan: int = 100_000) -> list[MapSpec]:
    """`maps` seeds per radius bin, scanning upward from seed_base (seeds whose map cannot place a start and a goal
    are skipped); ordered by group then seed."""
    from sim_bridge.world.generator import generate_world

    lo, hi = cfg.radius_range_m
    edges = np.linspace(lo, hi, cfg.groups + 1)
    labels = group_labels(cfg)
    chosen: dict[int, list[MapSpec]] = {k: [] for k in range(cfg.groups)}
    for seed in range(cfg.seed_base, cfg.seed_base + max_scan):
        r = seed_radius_m(seed)
        k = int(np.searchsorted(edges, r, side="right") - 1)
        if not 0 <= k < cfg.groups or len(chosen[k]) >= cfg.maps:
            continue
        try:
            generate_world(seed)
        except RuntimeError:
            continue
        chosen[k].append(MapSpec(seed, r, k, labels[k]))
        if all(len(v) >= cfg.maps for v in chosen.values()):
            break
    missing = [labels[k] for k, v in chosen.items() if len(v) < cfg.maps]
    if missing:
        raise RuntimeError(f"bench: fewer than {cfg.maps} maps found for groups {missing} in seeds "
                           f"{cfg.seed_base}-{cfg.seed_base + max_scan}; the generator's radius range is "
                           f"{RADIUS_RANGE_M}, expected radius_range_m inside it")
    return [m for k in range(cfg.groups) for m in chosen[k]]


def trial_goal(world, map_seed: int, trial: int, clearance_m: float = 1.3, max_tries: int = 2000) -> np.ndarray:
    """Trial 0: the world's goal; trial k: a goal in the goal strip (WorldConfig goal_x_m, start y + goal_gap_y_m,
    altitude_m) at least clearance_m from every obstacle and inside the bounds, seeded by (map_seed, k)."""
    from sim_bridge.world.model import WorldConfig
    from sim_bridge.world.sdf import distance_to_obstacles

    if trial == 0:
        return np.asarray(world.goal_enu_m, dtype=float)
    wc = WorldConfig()
    rng = np.random.default_rng([int(map_seed), int(trial)])
    start = np.asarray(world.start_enu_m, dtype=float)
    y_max = float(np.asarray(world.bounds_xy_m).reshape(-1)[3]) - 0.5
    for _ in range(max_tries):
        g = np.array([rng.uniform(*wc.goal_x_m), start[1] + rng.uniform(*wc.goal_gap_y_m), rng.uniform(*wc.altitude_m)])
        if g[1] < y_max and distance_to_obstacles(world, g[None, :])[0] >= clearance_m:
            return g
    return np.asarray(world.goal_enu_m, dtype=float)


def build_trials(cfg: BenchConfig, stacks: list[StackSpec], maps: list[MapSpec] | None = None) -> list[TrialSpec]:
    """Every (stack, map, trial), stacks innermost so that a partial run covers every stack evenly."""
    from sim_bridge.world.generator import generate_world

    maps = maps if maps is not None else select_maps(cfg)
    out: list[TrialSpec] = []
    for m in maps:
        world = generate_world(m.seed)
        start = tuple(float(x) for x in world.start_enu_m)
        for k in range(cfg.trials):
            goal = tuple(float(x) for x in trial_goal(world, m.seed, k))
            yaw = math.atan2(goal[1] - start[1], goal[0] - start[0]) if cfg.start_yaw == "goal" else 0.0
            for s in stacks:
                out.append(TrialSpec(stack=s, map_seed=m.seed, radius_m=m.radius_m, group=m.group, group_label=m.group_label,
                                     trial=k, start_enu_m=start, goal_enu_m=goal, start_yaw_enu_rad=yaw,
                                     timeout_s=cfg.timeout_s, goal_tolerance_m=cfg.goal_tolerance_m,
                                     reference_cell_m=cfg.reference_cell_m, half_width_m=cfg.half_width_m,
                                     drone_config=cfg.drone_config))
    return out


def default_stacks(model_dir: str | Path, variants_root: str | Path = "runs", reactive: bool = True) -> list[StackSpec]:
    """The model under test, the trained baselines that exist (runs/bench_fixed_speed/model,
    runs/bench_current_only/model, runs/bench_default_continued/model), and the reactive planner."""
    stacks = [StackSpec(Path(model_dir).name or "model", "mavrl", str(model_dir), "model under test")]
    root = Path(variants_root)
    for name, note in (("fixed_speed", "fixed speed (paper §V-B)"), ("current_only", "current-only latent I_t"),
                       ("default_continued", "the shipped run continued for the variants' PPO budget")):
        d = root / f"bench_{name}" / "model"
        if (d / "manifest.json").is_file():
            stacks.append(StackSpec(name, "mavrl", str(d), note))
    if reactive:
        stacks.append(StackSpec("reactive", "reactive", "", "motion primitives on the preprocessed depth, same MPC"))
    return stacks

