"""Benchmark results on disk: one CSV/JSON row per trial (with seeds and the replay command), per-group tables, p-values.

trials.csv / trials.json: every trial (stack, map seed, trial index, start, goal, outcome and metrics, and the
`mavrl dry-run --world SEED --goal E N U` line that replays it). summary.json / summary.md: per stack and
radius group (and "all") the success / collision / timeout rates, mean speed, AGV, path excess, energy,
relative end distance and processing time, and the permutation-test p-values of the success difference for
every pair of stacks per group: two-sided, one-sided where a claim has a direction (CLAIMS: the model under
test against that baseline), and Holm-adjusted over each group's pairs.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from mavrl_deploy.benchmark.runners import TrialResult
from mavrl_deploy.benchmark.stats import holm, permutation_test

# Claims with a direction, tested one-sided: the model under test (the first stack) against these baselines.
CLAIMS = {"current_only": "memory beats the current-only latent (paper §V-B)",
          "fixed_speed": "varying speed beats fixed speed (paper §V-B)",
          "reactive": "the learned policy beats the reactive planner on the same depth and MPC"}

CSV_FIELDS = ("stack", "kind", "model_dir", "mode", "group", "group_label", "radius_m", "map_seed", "trial", "start_e_m",
              "start_n_m", "start_u_m", "start_yaw_enu_rad", "goal_e_m", "goal_n_m", "goal_u_m", "outcome", "success",
              "collision", "timeout", "mission_time_s", "path_length_m", "reference_length_m", "straight_length_m",
              "agv_m_s", "mean_speed_m_s", "path_excess", "energy_per_m", "rel_end_distance", "tick_ms_p50", "tick_ms_p99",
              "wall_s", "replay")


def trial_row(r: TrialResult) -> dict[str, Any]:
    s, m = r.spec, r.metrics
    row = {"stack": s.stack.name, "kind": s.stack.kind, "model_dir": s.stack.model_dir, "mode": r.mode, "group": s.group,
           "group_label": s.group_label, "radius_m": s.radius_m, "map_seed": s.map_seed, "trial": s.trial,
           "start_e_m": s.start_enu_m[0], "start_n_m": s.start_enu_m[1], "start_u_m": s.start_enu_m[2],
           "start_yaw_enu_rad": s.start_yaw_enu_rad, "goal_e_m": s.goal_enu_m[0], "goal_n_m": s.goal_enu_m[1],
           "goal_u_m": s.goal_enu_m[2], "tick_ms_p50": r.tick_ms_p50, "tick_ms_p99": r.tick_ms_p99, "wall_s": r.wall_s,
           "replay": s.replay_command()}
    row.update({k: v for k, v in dataclasses.asdict(m).items()})
    return row


def _mean(values: list[float]) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else math.nan


def aggregate(rows: list[dict[str, Any]]) -> dict[str, float]:
    """The figures of a set of trials."""
    n = len(rows)
    succ = [r for r in rows if r["success"]]
    return {
        "trials": n,
        "success": sum(bool(r["success"]) for r in rows) / n if n else math.nan,
        "collision": sum(bool(r["collision"]) for r in rows) / n if n else math.nan,
        "timeout": sum(bool(r["timeout"]) for r in rows) / n if n else math.nan,
        "mean_speed_m_s": _mean([r["mean_speed_m_s"] for r in rows]),
        "mean_speed_success_m_s": _mean([r["mean_speed_m_s"] for r in succ]),
        "agv_m_s": _mean([r["agv_m_s"] for r in succ]),
        "mission_time_s": _mean([r["mission_time_s"] for r in succ]),
        "path_excess": _mean([r["path_excess"] for r in succ]),
        "energy_per_m": _mean([r["energy_per_m"] for r in succ]),
        "rel_end_distance": _mean([r["rel_end_distance"] for r in rows]),
        "tick_ms_p50": float(np.median([r["tick_ms_p50"] for r in rows])) if rows else math.nan,
        "tick_ms_p99": float(np.max([r["tick_ms_p99"] for r in rows])) if rows else math.nan,
    }


def summarise(rows: list[dict[str, Any]], n_permutations: int = 10_000) -> dict[str, Any]:
    """{"stacks": [...], "groups": [...], "table": {stack: {group: figures}}, "pvalues": [{a, b, group, diff, p}]}."""
    stacks = list(dict.fromkeys(r["stack"] for r in rows))
    groups = [g for _, g in sorted({(r["group"], r["group_label"]) for r in rows})] + ["all"]

    def sel(stack: str, group: str) -> list[dict[str, Any]]:
        return [r for r in rows if r["stack"] == stack and (group == "all" or r["group_label"] == group)]

    table = {s: {g: aggregate(sel(s, g)) for g in groups} for s in stacks}
    pvalues = []
    for (i, a), (j, b) in itertools.combinations(enumerate(stacks), 2):
        claim = CLAIMS.get(b) if i == 0 else None
        for g in groups:
            xa = [float(bool(r["success"])) for r in sel(a, g)]
            xb = [float(bool(r["success"])) for r in sel(b, g)]
            if xa and xb:
                diff, p = permutation_test(xa, xb, n_permutations, seed=1000 * i + j)
                row = {"a": a, "b": b, "group": g, "success_a": float(np.mean(xa)), "success_b": float(np.mean(xb)),
                       "diff": diff, "p": p, "n_a": len(xa), "n_b": len(xb), "claim": claim}
                if claim:
                    row["p_one_sided"] = permutation_test(xa, xb, n_permutations, seed=1000 * i + j, alternative="greater")[1]
                pvalues.append(row)
    for g in groups:  # one family per group: the p each pair is judged by (one-sided for a claim)
        family = [p for p in pvalues if p["group"] == g]
        for p, adj in zip(family, holm([p.get("p_one_sided", p["p"]) for p in family]), strict=True):
            p["p_holm"] = adj
    return {"stacks": stacks, "groups": groups, "table": table, "pvalues": pvalues, "n_permutations": n_permutations}


def _f(x: float, fmt: str = ".2f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def markdown_tables(summary: dict[str, Any], mode: str) -> list[str]:
    """One table per stack (rows = groups) and one p-value table (rows = groups, columns = stack pairs)."""
    lines: list[str] = []
    head = ("| group | trials | success | collision | timeout | speed m/s | AGV m/s | path excess | energy (m/s^2)/m | "
            "rel. end dist | tick ms p50 / p99 |")
    for s in summary["stacks"]:
        lines += [f"**{s}** ({mode})", "", head, "|---|---|---|---|---|---|---|---|---|---|---|"]
        for g in summary["groups"]:
            a = summary["table"][s][g]
            lines.append(f"| {g} | {a['trials']} | {_f(a['success'])} | {_f(a['collision'])} | {_f(a['timeout'])} | "
                         f"{_f(a['mean_speed_m_s'])} | {_f(a['agv_m_s'])} | {_f(a['path_excess'])} | {_f(a['energy_per_m'])} | "
                         f"{_f(a['rel_end_distance'])} | {_f(a['tick_ms_p50'])} / {_f(a['tick_ms_p99'])} |")
        lines.append("")
    pairs = list(dict.fromkeys((p["a"], p["b"]) for p in summary["pvalues"]))
    if pairs:
        lines += [f"Success difference a - b and its permutation-test p-value ({summary['n_permutations']} permutations; "
                  "two-sided, or one-sided `>` where the pair is a claim; Holm-adjusted over each group's pairs)", "",
                  "| group | " + " | ".join(f"{a} - {b}" for a, b in pairs) + " |", "|---|" + "---|" * len(pairs)]
        by = {(p["a"], p["b"], p["group"]): p for p in summary["pvalues"]}
        for g in summary["groups"]:
            cells = []
            for a, b in pairs:
                p = by.get((a, b, g))
                if p is None:
                    cells.append("-")
                elif "p_one_sided" in p:
                    cells.append(f"{p['diff']:+.2f} (p(>)={p['p_one_sided']:.3f}, Holm {p['p_holm']:.3f})")
                else:
                    cells.append(f"{p['diff']:+.2f} (p={p['p']:.3f}, Holm {p['p_holm']:.3f})")
            lines.append(f"| {g} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def figure_lines(summary: dict[str, Any], mode: str) -> list[str]:
    """name=value lines: per stack the overall success, speed, AGV and tick time, and per group the success."""
    out = []
    for s in summary["stacks"]:
        a = summary["table"][s]["all"]
        out += [f"{mode}_{s}_success={_f(a['success'], '.3f')}", f"{mode}_{s}_speed_m_s={_f(a['mean_speed_m_s'], '.3f')}",
                f"{mode}_{s}_agv_m_s={_f(a['agv_m_s'], '.3f')}", f"{mode}_{s}_tick_ms_p50={_f(a['tick_ms_p50'], '.3f')}"]
        for g in summary["groups"][:-1]:
            out.append(f"{mode}_{s}_success_{g}={_f(summary['table'][s][g]['success'], '.3f')}")
    for p in summary["pvalues"]:
        if p["group"] == "all":
            out.append(f"{mode}_p_{p['a']}_vs_{p['b']}={p['p']:.4f}")
            if "p_one_sided" in p:
                out.append(f"{mode}_p_{p['a']}_gt_{p['b']}={p['p_one_sided']:.4f}")
            if "p_holm" in p:
                kind = "gt" if "p_one_sided" in p else "vs"
                out.append(f"{mode}_p_holm_{p['a']}_{kind}_{p['b']}={p['p_holm']:.4f}")
    return out


def write_results(out_dir: Path, results: list[TrialResult], meta: dict[str, Any], n_permutations: int) -> dict[str, Any]:
    """trials.csv, trials.json, summary.json, summary.md in out_dir; returns the summary."""
    return write_rows(out_dir, [trial_row(r) for r in results], meta, n_permutations)


def read_rows(run_dir: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(rows, meta) of an earlier run's trials.json, with a clear error when it is not one. A run stopped before
    the end has only partial_trials.jsonl (one row per line) and the meta of its trials.json-less start: its rows
    are read from there, meta from the first row's stack and the rows themselves."""
    path = Path(run_dir) / "trials.json"
    part = Path(run_dir) / "partial_trials.jsonl"
    if not path.is_file() and part.is_file():
        rows = [json.loads(line) for line in part.read_text().splitlines() if line.strip()]
        if not rows:
            raise ValueError(f"{part}: no finished trials")
        return rows, {"mode": rows[0]["mode"], "map_seeds": sorted({r["map_seed"] for r in rows}), "partial": True,
                      "config": {"trials": max(r["trial"] for r in rows) + 1}}
    try:
        data = json.loads(path.read_text())
        return list(data["trials"]), dict(data["meta"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a `mavrl bench` trials.json ({exc})") from exc


def merge_runs(run_dirs: list[Path]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The rows of several runs of the same maps, trials and mode (e.g. stacks benchmarked at different times)."""
    rows: list[dict[str, Any]] = []
    metas = []
    for d in run_dirs:
        r, m = read_rows(d)
        rows += r
        metas.append(m)
    base = metas[0]
    for d, m in zip(run_dirs, metas, strict=True):
        if m.get("mode") != base.get("mode") or m.get("map_seeds") != base.get("map_seeds") \
                or m.get("config", {}).get("trials") != base.get("config", {}).get("trials"):
            raise ValueError(f"{d}: mode, map seeds or trials differ from {run_dirs[0]}; only runs of the same trials merge")
    seen = set()
    for r in rows:
        key = (r["stack"], r["map_seed"], r["trial"])
        if key in seen:
            raise ValueError(f"merge: trial {key} appears twice; each stack must come from one run")
        seen.add(key)
    meta = {**base, "merged_from": [str(d) for d in run_dirs], "wall_s": sum(float(m.get("wall_s", 0)) for m in metas),
            "stacks": [s for m in metas for s in m.get("stacks", [])]}
    return rows, meta


def write_rows(out_dir: Path, rows: list[dict[str, Any]], meta: dict[str, Any], n_permutations: int) -> dict[str, Any]:
    """trials.csv, trials.json, summary.json, summary.md from trial rows; returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with (out_dir / "trials.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_FIELDS))
        w.writeheader()
        for row in rows:
            w.writerow({k: row[k] for k in CSV_FIELDS})
    (out_dir / "trials.json").write_text(json.dumps(clean_json({"meta": meta, "trials": rows}), indent=1,
                                                    default=_json_default))
    summary = summarise(rows, n_permutations)
    summary["meta"] = meta
    (out_dir / "summary.json").write_text(json.dumps(clean_json(summary), indent=1, default=_json_default))
    mode = meta.get("mode", "")
    text = [f"# mavrl bench ({mode})", "",
            f"{len(rows)} trials; maps {meta.get('map_seeds')}; wall {meta.get('wall_s', 0):.0f} s", ""]
    text += markdown_tables(summary, mode) + ["```"] + figure_lines(summary, mode) + ["```", ""]
    (out_dir / "summary.md").write_text("\n".join(text))
    return summary


def clean_json(o: Any) -> Any:
    """NaN / inf become null (strict JSON), recursively; numpy scalars become Python numbers."""
    if isinstance(o, dict):
        return {k: clean_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [clean_json(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)
