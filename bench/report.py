"""docs/benchmarks.md and README.md's results table, written from bench/results/*.json and the shipped model's eval.json.

Every figure in those two places comes from here, so neither can drift from the measurements: the test suite
(tests/test_bench_report.py) fails when either differs from what this script writes now. After a benchmark has
written its JSON (and it is committed with `git add -f`), run:

    python bench/report.py           # rewrite docs/benchmarks.md and the table in README.md
    python bench/report.py --check   # write nothing; exit 1 naming each stale file

A results file this script has no description for still gets a section (its figures, under its file name), so
a new benchmark shows up in the docs the moment its JSON is committed. Paths inside the JSON files (the machine
that ran them) are shown relative to the repository.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections import Counter
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
README_BEGIN = "<!-- results table: written by `python bench/report.py` from bench/results/*.json; do not edit -->"
README_END = "<!-- end of the results table -->"
# Keys that say under what conditions a run was made; shown in a section's context line, not among its figures.
CONTEXT_KEYS = ("model", "finetuned", "mode", "setpoint", "maps", "minutes", "warmup_missions", "noise", "world_seed",
                "config_note")
NON_FIGURES = {"world_obstacles", "numba_threads", "load_avg_1min_end", "load_average", "loadavg_1min",
               "python_loop_1m_ms", "seed_base", "kin_episodes_per_map", "wall_s", "long", "pinned"}


@dataclasses.dataclass(frozen=True)
class Section:
    """How one results file is introduced: its title, the command that writes it, and what it measures."""

    stem: str
    title: str
    command: str
    what: str


SECTIONS = (
    Section("policy_latency", "Policy tick (ONNX Runtime)", "python bench/policy_latency.py",
            "One policy step of the shipped model as the daemon runs it (the fused step.onnx on one thread), against "
            "the torch modules it was exported from, alternating in the same process."),
    Section("live_view", "Live view (Foxglove WebSocket)", "python bench/live_view.py",
            "The flight loop's tick in lockstep flights with `--live` on (a Foxglove client subscribed to every "
            "channel) and off, alternating map by map in the same process; and the /tf record's encoding on the "
            "log's writer thread, the official protobuf schema against the same transforms as JSON."),
    Section("mpc", "MPC solve", "python bench/mpc.py",
            "One real-time iteration of the MPC (compiled stage linearisation + HPIPM) per 100 Hz tick of the "
            "simulated quadrotor tracking a policy-like reference, on one core, against IPOPT (CasADi Opti) solving "
            "the same NLP to convergence in the same run; the geometric fallback flies the same reference."),
    Section("camera", "Simulated depth camera", "python bench/camera.py",
            "One 848x480 D435i-like frame with the parametric stereo error model on one core, batched 256x256 "
            "training frames on all cores, against the naive numpy renderer in the same run."),
    Section("sim_speed", "Simulator speed", "python bench/sim_speed.py",
            "The lockstep simulator (PX4-like autopilot, quadrotor, every telemetry stream over UDP) on one core: "
            "sim seconds per wall second (rtf), with and without the 848x480 camera, against the bare physics."),
    Section("train_throughput", "Training environment throughput", "python bench/train_throughput.py --long",
            "Steps per second of the 40-drone kinematic training environment (render, preprocess, VAE encoder, "
            "LSTM) against an fp32 one-lane baseline in the same process, and one PPO iteration end to end."),
    Section("dry_run_success_lockstep", "Deployment path against the training environment (lockstep)",
            "python bench/dry_run_success.py --lockstep",
            "The flight daemon's loop (camera with stereo error, depth.py, ONNX policy, MPC, MAVLink over UDP, "
            "PX4-like autopilot) on 20 seeded maps (Poisson radius 4-5 m) against the in-process lockstep sim, "
            "and the same model's torch weights in the kinematic training env on the same maps (baseline)."),
    Section("dry_run_success", "Deployment path against the training environment (real time)",
            "python bench/dry_run_success.py",
            "As above with `mavrl dry-run` itself: the simulator as its own process, in real time. Which maps "
            "fail varies from one real-time run to the next."),
    Section("soak", "Soak", "python bench/soak.py --minutes 10",
            "Repeated lockstep missions with one policy, MPC and log writer per process: failsafes, deadline "
            "misses, memory growth after the warm-up missions (target <= 5 %) and log messages lost (target 0)."),
    Section("finetune_domain_shift_hall", "Fine-tuning across a domain shift (indoor hall)",
            "python bench/finetune_domain_shift.py --domain hall --out runs/finetune_hall3 --eval-maps 10 --workers 2",
            "The shipped model flies lockstep missions in every map walled in as an indoor arena (the paper's "
            "background close behind the obstacles), D435i at 424x240 @ 15 fps, until 5 min of flight are logged; "
            "`mavrl finetune` on those logs; held-out Table II errors (grey levels) before and after; then parent "
            "and fine-tuned model fly the same hall maps."),
    Section("dry_run_success_lockstep_finetune_hall3_model", "The hall-fine-tuned model on the forest maps",
            "python bench/dry_run_success.py --lockstep --model runs/finetune_hall3/model",
            "The model fine-tuned above, flown on the lockstep bench's 20 forest maps."),
    Section("mavrl_bench_kinematic_summary", "mavrl bench, kinematic mode",
            "mavrl bench --mode kinematic --maps 24 --trials 10 --baseline varying_20=MODEL --variants-root DIR",
            "AvoidBench-style: 24 seeded maps in six Poisson-radius groups over r = 2.1-5.3 m (denser = lower TRAV), "
            "10 goals a map (240 trials a stack), in the training env. `default` is the shipped model; "
            "`varying_20` the same recipe's student after 20 DAgger rounds (before the 10 dense rounds), and "
            "`fixed_speed` the same 20 rounds with the expert at one speed (2.5 m/s; paper §V-B): the claim's "
            "pair at equal training budgets, though not at matched mean speed (the fixed-speed student flies "
            "slower than its expert); the reactive planner (motion primitives on the same depth image "
            "through the same MPC) is the classical baseline."),
    Section("mavrl_bench_full_summary", "mavrl bench, full mode",
            "mavrl bench --mode full --maps 12 --trials 5 --stacks default --no-reactive",
            "60 trials through the FlightLoop of `mavrl fly` against the lockstep sim (stereo-error camera, "
            "depth.py, ONNX policy, proximity guard, MPC, MAVLink/UDP, PX4-like autopilot) on a virtual clock."),
    Section("mavrl_bench_full_kinematic_summary", "mavrl bench, kinematic mode on the full mode's trials",
            "mavrl bench --mode kinematic --maps 12 --trials 5 --stacks default,reactive",
            "The full mode's 60 trials in the training env: the baseline of the full-minus-kinematic gap."),
)


def _rel(value: object) -> str:
    """A path from a results file, relative to the repository (those files record the machine's absolute paths)."""
    text = str(value)
    if not text.startswith("/"):
        return text
    parts = Path(text).parts
    for anchor in ("models", "runs", "calibration"):
        if anchor in parts:
            return "/".join(parts[len(parts) - 1 - parts[::-1].index(anchor):])
    return Path(text).name


def fmt(value: object) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower() if isinstance(value, bool) else "-"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        if value != 0 and abs(value) < 0.001:
            return f"{value:.2e}"
        return f"{value:.4g}" if abs(value) < 1000 else f"{value:,.0f}"
    if isinstance(value, (list, tuple)):
        return ", ".join(fmt(v) for v in value)
    return _rel(value)


def load_results(results_dir: Path) -> dict[str, dict]:
    out = {}
    for path in sorted(results_dir.glob("*.json")):
        out[path.stem] = json.loads(path.read_text(encoding="utf-8"))
    return out


def _figures(data: dict) -> dict:
    if isinstance(data.get("figures"), dict):
        return data["figures"]
    return {k: v for k, v in data.items()
            if k not in NON_FIGURES and isinstance(v, (int, float)) and not isinstance(v, bool)}


def _context(data: dict) -> str:
    meta = data.get("meta") if isinstance(data.get("meta"), dict) else {}
    items = []
    for key in CONTEXT_KEYS:
        value = data.get(key, meta.get(key))
        if value is not None and value != "" and not isinstance(value, dict):
            items.append(f"{key.replace('_', ' ')}: {fmt(value)}")
    domain = data.get("domain")
    if isinstance(domain, dict):
        items += [f"domain {k}: {fmt(v)}" for k, v in domain.items()]
    return "; ".join(items)


def _run_outcomes(runs: list, key: str = "outcome", seed: str = "seed") -> str:
    counts = Counter(str(r.get(key)) for r in runs)
    line = ", ".join(f"{n} {outcome}" for outcome, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
    missed = [f"{r.get(seed)} ({r.get(key)})" for r in runs if r.get(key) != "arrived"]
    if missed and len(missed) < len(runs):
        line += "; not arrived: " + ", ".join(missed)
    return line


def _figures_section(sec: Section, data: dict) -> list[str]:
    lines = [f"## {sec.title}", "", sec.what, "", f"`{sec.command}` -> `bench/results/{sec.stem}.json`", ""]
    context = _context(data)
    if context:
        lines += [f"Conditions: {context}.", ""]
    lines += ["| figure | value |", "|---|---|"]
    lines += [f"| `{k}` | {fmt(v)} |" for k, v in _figures(data).items()]
    lines.append("")
    for key, label in (("runs", "Per map"), ("parent_runs", "Parent, per map"), ("finetuned_runs", "Fine-tuned, per map"),
                       ("missions", "Missions")):
        runs = data.get(key)
        if isinstance(runs, list) and runs:
            seed = "world_seed" if key == "missions" else "seed"
            lines += [f"{label}: {_run_outcomes(runs, seed=seed)}.", ""]
    return lines


def _bench_section(sec: Section, data: dict) -> list[str]:
    """A `mavrl bench` summary.json: success per Poisson-radius group, the all-trials metrics, the p-values."""
    stacks, groups, table = data["stacks"], data["groups"], data["table"]
    per_group = [g for g in groups if g != "all"]
    meta = data.get("meta", {})
    lines = [f"## {sec.title}", "", sec.what, "", f"`{sec.command}` -> `bench/results/{sec.stem}.json`", ""]
    notes = {s.get("name"): s.get("note") for s in meta.get("stacks", []) if isinstance(s, dict)}
    if meta.get("wall_s") is not None:
        lines += [f"Wall time {fmt(meta['wall_s'])} s with {fmt(meta.get('workers'))} workers; "
                  f"map seeds {fmt(meta.get('map_seeds', []))}.", ""]
    lines += ["Success per group (denser first) and over all trials:", "",
              "| stack | " + " | ".join(per_group) + " | all | collision | speed m/s | AGV m/s | path excess | "
              "energy (m/s^2)/m | tick p50 ms |",
              "|---|" + "---|" * (len(per_group) + 7)]
    for s in stacks:
        row, a = table[s], table[s]["all"]
        cells = [_fixed(row[g]["success"], 2) for g in per_group] + [
            f"**{_fixed(a['success'], 3)}**", _fixed(a["collision"], 3), _fixed(a["mean_speed_m_s"], 2),
            _fixed(a["agv_m_s"], 2), _fixed(a["path_excess"], 2), _fixed(a["energy_per_m"], 2),
            _fixed(a.get("tick_ms_p50"), 2)]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("")
    if any(notes.values()):
        lines += ["Stacks: " + "; ".join(f"`{k}` {v}" for k, v in notes.items() if v) + ".", ""]
    pairs = [p for p in data.get("pvalues", []) if p.get("group") == "all"]
    if pairs:
        lines += [f"Success difference over all trials, permutation test ({fmt(data.get('n_permutations'))} "
                  "permutations, two-sided):", "", "| a | b | success a | success b | p |", "|---|---|---|---|---|"]
        lines += [f"| {p['a']} | {p['b']} | {_fixed(p['success_a'], 3)} | {_fixed(p['success_b'], 3)} | "
                  f"{_fixed(p['p'], 4)} |" for p in pairs]
        significant = [f"{p['a']} vs {p['b']}" for p in pairs if p["p"] < 0.05]
        lines += ["", "Significant at p < 0.05: " + (", ".join(significant) if significant else "none") + ".", ""]
    return lines


def _gap_line(full: dict, kinematic: dict) -> list[str]:
    """Full minus kinematic success, in points, where both summaries ran the same trials."""
    same = all(full.get("meta", {}).get(k) == kinematic.get("meta", {}).get(k) for k in ("map_seeds",)) and \
        all(full["meta"]["config"].get(k) == kinematic["meta"]["config"].get(k) for k in ("trials", "seed_base", "groups"))
    stacks = [s for s in full["stacks"] if s in kinematic["table"]]
    if not same or not stacks:
        return []
    gaps = [f"{s} {100 * (full['table'][s]['all']['success'] - kinematic['table'][s]['all']['success']):+.1f}"
            for s in stacks]
    return ["Full minus kinematic success on the same trials, in points: " + ", ".join(gaps) + ".", ""]


def _is_bench_summary(data: dict) -> bool:
    return all(k in data for k in ("stacks", "groups", "table"))


def render_benchmarks(results: dict[str, dict]) -> str:
    lines = ["# Benchmarks", "",
             "Written by `python bench/report.py` from `bench/results/*.json`: do not edit by hand (a test fails when "
             "this file differs from what the script writes). Each figure is a `name=value` line the named command "
             "prints; medians and p99 are of the whole run, ratios against a baseline run in the same process. The "
             "machine is a shared 2-core x86 VM without a GPU: wall-clock figures move with its load, ratios and "
             "CPU-time figures much less.", ""]
    known = {s.stem: s for s in SECTIONS}
    order = [s.stem for s in SECTIONS if s.stem in results] + sorted(set(results) - set(known))
    lines += ["| section | results file |", "|---|---|"]
    for stem in order:
        title = known[stem].title if stem in known else stem
        lines.append(f"| [{title}](#{_anchor(title)}) | `bench/results/{stem}.json` |")
    lines.append("")
    for stem in order:
        sec = known.get(stem) or Section(stem, stem, f"see bench/README.md ({stem})", "No description in bench/report.py yet.")
        data = results[stem]
        lines += _bench_section(sec, data) if _is_bench_summary(data) else _figures_section(sec, data)
        same_trials = "mavrl_bench_full_kinematic_summary"
        if stem == "mavrl_bench_full_summary" and same_trials in results:
            lines += _gap_line(data, results[same_trials])
    return "\n".join(lines).rstrip() + "\n"


def _anchor(title: str) -> str:
    """GitHub's heading anchor: lower case, punctuation dropped, spaces as hyphens."""
    return "".join(c for c in title.lower() if c.isalnum() or c in " -_").replace(" ", "-")


def _get(results: dict, stem: str, key: str):
    data = results.get(stem, {})
    return _figures(data).get(key) if data else None


def _fixed(value: object, digits: int) -> str:
    return f"{value:.{digits}f}" if isinstance(value, (int, float)) and math.isfinite(value) else fmt(value)


def render_readme_table(results: dict[str, dict], model_eval: dict) -> str:
    """The README's one results table: the headline figures, each with the command and file it comes from."""
    rows = []
    g = model_eval.get("groups", {})
    if "sparse" in g and "dense" in g:
        rows.append(("Shipped model in the training env, unseen maps (100 episodes a group)",
                     f"success sparse {_fixed(g['sparse']['success'], 3)}, dense {_fixed(g['dense']['success'], 3)}; "
                     f"speed {_fixed(g['sparse']['speed_m_s'], 2)} / {_fixed(g['dense']['speed_m_s'], 2)} m/s",
                     "`mavrl train evaluate`", "models/default/eval.json"))
    for stem, what in (("dry_run_success_lockstep", "Deployment path, 20 maps, lockstep"),
                       ("dry_run_success", "Deployment path, 20 maps, real time")):
        if stem in results:
            rows.append((what, f"{_get(results, stem, 'dry_run_success')} arrived (training env "
                         f"{_get(results, stem, 'kinematic_success')}); loop tick p99 "
                         f"{_fixed(_get(results, stem, 'tick_ms_p99'), 2)} ms",
                         f"`python bench/dry_run_success.py{' --lockstep' if 'lockstep' in stem else ''}`",
                         f"bench/results/{stem}.json"))
    if "policy_latency" in results:
        rows.append(("Policy tick, one CPU thread",
                     f"p50 {_fixed(_get(results, 'policy_latency', 'policy_tick_ms_p50'), 3)} ms, "
                     f"p99 {_fixed(_get(results, 'policy_latency', 'policy_tick_ms_p99'), 3)} ms, "
                     f"{_fixed(_get(results, 'policy_latency', 'policy_speedup_vs_torch'), 2)}x faster than torch",
                     "`python bench/policy_latency.py`", "bench/results/policy_latency.json"))
    if "mpc" in results:
        rows.append(("MPC solve, one core", f"p50 {_fixed(_get(results, 'mpc', 'mpc_solve_ms_p50'), 2)} ms, "
                     f"p99 {_fixed(_get(results, 'mpc', 'mpc_solve_ms_p99'), 2)} ms, "
                     f"{_fixed(_get(results, 'mpc', 'mpc_speedup_vs_ipopt'), 0)}x faster than IPOPT",
                     "`python bench/mpc.py`", "bench/results/mpc.json"))
    for stem, mode in (("mavrl_bench_kinematic_summary", "kinematic"), ("mavrl_bench_full_summary", "full")):
        if stem in results:
            t = results[stem]["table"]
            rows.append((f"`mavrl bench --mode {mode}`, success (AGV) over {t[results[stem]['stacks'][0]]['all']['trials']} "
                         "trials", ", ".join(f"{s} {_fixed(t[s]['all']['success'], 3)} ({_fixed(t[s]['all']['agv_m_s'], 2)} "
                                             "m/s)" for s in results[stem]["stacks"]),
                         f"`mavrl bench --mode {mode}`", f"bench/results/{stem}.json"))
    if "soak" in results:
        rows.append(("Soak, 10 minutes", f"{_get(results, 'soak', 'soak_missions')} missions, RSS growth "
                     f"{_fixed(_get(results, 'soak', 'rss_growth_pct'), 2)} %, "
                     f"{_get(results, 'soak', 'log_messages_lost')} log messages lost", "`python bench/soak.py`",
                     "bench/results/soak.json"))
    if "train_throughput" in results:
        rows.append(("Training env, 40 drones",
                     f"{_fixed(_get(results, 'train_throughput', 'train_env_steps_per_s'), 0)} steps/s "
                     f"({_fixed(_get(results, 'train_throughput', 'train_env_speedup_vs_baseline'), 2)}x the fp32 "
                     "one-lane baseline)", "`python bench/train_throughput.py`", "bench/results/train_throughput.json"))
    lines = [README_BEGIN, "", "| what | figure | command | results |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | `{d}` |" for a, b, c, d in rows]
    return "\n".join(lines + ["", README_END])


def splice_readme(readme: str, table: str) -> str:
    """README.md with its results table replaced; raises ValueError when the markers are missing."""
    start, end = readme.find(README_BEGIN), readme.find(README_END)
    if start < 0 or end < start:
        raise ValueError(f"README.md has no results table markers ({README_BEGIN!r} ... {README_END!r})")
    return readme[:start] + table + readme[end + len(README_END):]


def render_all(root: Path = REPO_ROOT) -> dict[Path, str]:
    """Every file this script owns (or owns a part of), as it should read now."""
    results = load_results(root / "bench" / "results")
    eval_path = root / "models" / "default" / "eval.json"
    model_eval = json.loads(eval_path.read_text(encoding="utf-8")) if eval_path.is_file() else {}
    readme = root / "README.md"
    return {root / "docs" / "benchmarks.md": render_benchmarks(results),
            readme: splice_readme(readme.read_text(encoding="utf-8"), render_readme_table(results, model_eval))}


def stale(root: Path = REPO_ROOT) -> list[Path]:
    return [p for p, text in render_all(root).items() if not p.is_file() or p.read_text(encoding="utf-8") != text]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file is out of date")
    args = ap.parse_args(argv)
    if args.check:
        out = stale()
        for p in out:
            print(f"{p.relative_to(REPO_ROOT)}: stale, run python bench/report.py", file=sys.stderr)
        return 1 if out else 0
    for path, text in render_all().items():
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path.relative_to(REPO_ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
