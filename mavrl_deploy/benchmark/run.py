"""`mavrl bench` end to end: build the trials, fly them on local processes (or Ray tasks), write tables and plots.

The unit of work is a task: in kinematic mode all trials of one (stack, map) batched in one training env, in
full mode one trial. Local runs use a `concurrent.futures.ProcessPoolExecutor` (spawned workers, one torch /
ONNX Runtime thread each, heavy objects cached per worker); `ray_address` runs the very same task function as
Ray tasks (`ray.init(address)`, "local" for a local cluster), imported only then.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mavrl_deploy.benchmark.runners import TrialResult, run_map_kinematic, run_trial_full, worker_init
from mavrl_deploy.benchmark.trial import BenchConfig, StackSpec, TrialSpec, build_trials, select_maps

RAY_MISSING = ("--ray needs Ray, which is not installed in this environment: `pip install ray` (an optional extra, not "
               "needed for local runs)")


class BenchError(RuntimeError):
    """A benchmark could not run (a missing model, Ray not installed, a task failed)."""


def run_task(mode: str, specs: list[TrialSpec]) -> list:
    """One task: kinematic = the trials of one (stack, map) batched; full = each trial in turn; "reference" = the
    A* reference lengths of the specs (floats)."""
    if mode == "reference":
        from mavrl_deploy.benchmark.runners import reference_for

        return [reference_for(s) for s in specs]
    if mode == "kinematic":
        return run_map_kinematic(specs)
    return [run_trial_full(s) for s in specs]


def make_tasks(mode: str, trials: list[TrialSpec]) -> list[list[TrialSpec]]:
    if mode == "full":
        return [[t] for t in trials]
    groups: dict[tuple, list[TrialSpec]] = {}
    for t in trials:
        groups.setdefault((t.stack.name, t.map_seed), []).append(t)
    return list(groups.values())


def _absolute(stacks: list[StackSpec]) -> list[StackSpec]:
    """Model paths made absolute, so a worker with another working directory (Ray) finds them."""
    out = []
    for s in stacks:
        if s.kind == "mavrl":
            p = Path(s.model_dir)
            if not (p / "manifest.json").is_file() and not (p / "torch" / "config.json").is_file() \
                    and not (p / "config.json").is_file():
                raise BenchError(f"stack {s.name!r}: {p} is neither an exported model folder (manifest.json) nor a "
                                 "torch checkpoint; export one with `mavrl export --checkpoint DIR --out DIR`")
            s = dataclasses.replace(s, model_dir=str(p.resolve()))
        out.append(s)
    return out


class Backend:
    """Where tasks run: inline (workers <= 1), a local spawned process pool, or Ray tasks. A context manager, so the
    pool's workers (and their cached models) serve every phase of a benchmark."""

    def __init__(self, workers: int, ray_address: str | None = None):
        self.workers, self.ray_address = int(workers), ray_address
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._ray: Any = None

    def __enter__(self) -> Backend:
        if self.ray_address:
            try:
                import ray
            except ImportError as exc:
                raise BenchError(RAY_MISSING) from exc
            local = self.ray_address == "local"
            try:
                ray.init(address=None if local else self.ray_address, ignore_reinit_error=True, include_dashboard=False,
                         num_cpus=self.workers if local else None)
            except Exception as exc:  # Ray raises bare Exception / ConnectionError when its node does not come up
                raise BenchError(f"ray.init(address={self.ray_address!r}) failed: {exc}") from exc
            self._ray = ray
            self._remote = ray.remote(num_cpus=1)(run_task)
        elif self.workers > 1:
            self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=self.workers, initializer=worker_init,
                                                                mp_context=multiprocessing.get_context("spawn"))
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._ray is not None and self.ray_address == "local":
            self._ray.shutdown()

    def run(self, mode: str, tasks: list[list[TrialSpec]],
            progress: Callable[[int, int, list], None] | None = None) -> list:
        """Every task's results, flattened in task order."""
        results: list[list | None] = [None] * len(tasks)

        def done(k: int, value: list) -> None:
            results[k] = value
            if progress:
                progress(sum(r is not None for r in results), len(tasks), value)

        if self._ray is not None:
            refs = {self._remote.remote(mode, t): k for k, t in enumerate(tasks)}
            pending = list(refs)
            while pending:
                ready, pending = self._ray.wait(pending, num_returns=1)
                for ref in ready:
                    done(refs[ref], self._ray.get(ref))
        elif self._pool is not None:
            futs = {self._pool.submit(run_task, mode, t): k for k, t in enumerate(tasks)}
            for fut in concurrent.futures.as_completed(futs):
                k = futs[fut]
                try:
                    value = fut.result()
                except Exception as exc:
                    for f in futs:
                        f.cancel()
                    raise BenchError(f"bench {mode} task {k} ({tasks[k][0].stack.name}, map {tasks[k][0].map_seed}) "
                                     f"failed: {type(exc).__name__}: {exc}") from exc
                done(k, value)
        else:
            for k, t in enumerate(tasks):
                done(k, run_task(mode, t))
        return [r for rs in results for r in rs]


def group_trav(maps: list, grid_step_m: float = 2.0) -> dict[str, float]:
    """Mean TRAV (m) of the maps of each group (sim_bridge.world.trav.traversability on a 2 m grid: within ~10 % of 1 m)."""
    from sim_bridge.world.generator import generate_world
    from sim_bridge.world.trav import traversability

    acc: dict[str, list[float]] = {}
    for m in maps:
        acc.setdefault(m.group_label, []).append(float(traversability(generate_world(m.seed), grid_step_m=grid_step_m).trav_m))
    return {g: sum(v) / len(v) for g, v in acc.items()}


def run_bench(cfg: BenchConfig, stacks: list[StackSpec], out_dir: Path, ray_address: str | None = None,
              print_fn: Callable[[str], None] = print, trajectories: int = 3) -> dict[str, Any]:
    """Fly every trial, write trials.csv/json, summary.json/md and the PNGs to out_dir; print the figure lines."""
    from mavrl_deploy.benchmark import plots, report

    t0 = time.monotonic()
    stacks = _absolute(stacks)
    maps = select_maps(cfg)
    trials = build_trials(cfg, stacks, maps)
    workers = cfg.workers or os.cpu_count() or 1

    from mavrl_deploy.benchmark.report import clean_json, trial_row

    partial = out_dir / "partial_trials.jsonl"
    out_dir.mkdir(parents=True, exist_ok=True)
    partial.write_text("")

    def progress(done: int, total: int, res: list[TrialResult]) -> None:
        # Every finished trial is on disk at once: a run stopped early still has its rows (merge them with --merge).
        with partial.open("a") as f:
            for x in res:
                f.write(json.dumps(clean_json(trial_row(x))) + "\n")
        r = res[0]
        el = time.monotonic() - t0
        print_fn(f"[{done}/{total}] {r.spec.stack.name} map {r.spec.map_seed} ({r.spec.group_label}) "
                 f"{', '.join(x.metrics.outcome for x in res)} ({el:.0f} s elapsed, ~{el / done * (total - done):.0f} s left)")

    with Backend(workers, ray_address) as backend:
        # The A* references once per (map, goal), shared by every stack's trial of it.
        unique = list({(t.map_seed, t.goal_enu_m): t for t in trials}.values())
        chunks = [unique[k::workers] for k in range(min(workers, len(unique)))]
        refs = backend.run("reference", chunks)
        ref_of = {(t.map_seed, t.goal_enu_m): r for t, r in zip([t for c in chunks for t in c], refs, strict=True)}
        trials = [dataclasses.replace(t, reference_length_m=ref_of[(t.map_seed, t.goal_enu_m)]) for t in trials]
        tasks = make_tasks(cfg.mode, trials)
        print_fn(f"mavrl bench: {cfg.mode} mode, {len(stacks)} stacks ({', '.join(s.name for s in stacks)}), {len(maps)} "
                 f"maps (seeds {[m.seed for m in maps]}), {cfg.trials} trials per map: {len(trials)} trials in {len(tasks)} "
                 f"tasks on {'Ray ' + ray_address if ray_address else f'{workers} local processes'}")
        results = backend.run(cfg.mode, tasks, progress)
    trav = group_trav(maps)
    meta = {"mode": cfg.mode, "config": dataclasses.asdict(cfg), "stacks": [dataclasses.asdict(s) for s in stacks],
            "map_seeds": [m.seed for m in maps], "maps": [dataclasses.asdict(m) for m in maps], "group_trav_m": trav,
            "workers": workers, "ray": ray_address, "wall_s": time.monotonic() - t0}
    summary = report.write_results(out_dir, results, meta, cfg.permutations)
    partial.unlink(missing_ok=True)
    summary["trav"] = trav
    plots.plot_groups(summary, out_dir / "groups.png", cfg.mode)
    plots.plot_pareto(summary, out_dir / "pareto.png", cfg.mode)
    _plot_chosen(results, maps, out_dir, cfg.mode, trajectories)
    wall = time.monotonic() - t0
    for line in report.figure_lines(summary, cfg.mode):
        print_fn(line)
    print_fn(f"{cfg.mode}_bench_wall_s={wall:.1f}")
    print_fn(f"wrote {out_dir}/trials.csv, trials.json, summary.json, summary.md, groups.png, pareto.png, trajectory_*.png")
    summary["wall_s"] = wall
    return summary


def _plot_chosen(results: list[TrialResult], maps: list, out_dir: Path, mode: str, n: int) -> None:
    """Trial 0 of the first map of up to n groups spread from dense to sparse: every stack side by side."""
    from mavrl_deploy.benchmark import plots
    from sim_bridge.world.generator import generate_world

    firsts = list({m.group: m for m in reversed(maps)}.values())[::-1]
    firsts.sort(key=lambda m: m.group)
    if not firsts or n <= 0:
        return
    picks = sorted({firsts[round(k * (len(firsts) - 1) / max(n - 1, 1))].seed for k in range(min(n, len(firsts)))})
    for seed in picks:
        rs = [r for r in results if r.spec.map_seed == seed and r.spec.trial == 0]
        if not rs:
            continue
        world = generate_world(seed)
        m = rs[0].spec
        plots.plot_trial_paths(world, rs, out_dir / f"trajectory_{mode}_map{seed}.png",
                               f"{mode}: map {seed} (Poisson r = {m.radius_m:.2f} m, {m.group_label}), trial 0; replay: "
                               f"{m.replay_command()}")


def success_gap_lines(full_rows: list[dict[str, Any]], kin_rows: list[dict[str, Any]]) -> list[str]:
    """Full minus kinematic success (percentage points) per stack, over the (map, trial) pairs both runs flew."""
    out = []
    kin = {(r["stack"], r["map_seed"], r["trial"]): bool(r["success"]) for r in kin_rows}
    for s in dict.fromkeys(r["stack"] for r in full_rows):
        pairs = [(bool(r["success"]), kin[(s, r["map_seed"], r["trial"])]) for r in full_rows
                 if r["stack"] == s and (s, r["map_seed"], r["trial"]) in kin]
        if pairs:
            f = sum(p[0] for p in pairs) / len(pairs)
            k = sum(p[1] for p in pairs) / len(pairs)
            out += [f"gap_{s}_trials={len(pairs)}", f"gap_{s}_full_success={f:.3f}", f"gap_{s}_kinematic_success={k:.3f}",
                    f"gap_full_minus_kinematic_{s}_success_points={100.0 * (f - k):+.1f}"]
    return out
