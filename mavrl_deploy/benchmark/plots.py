"""Benchmark figures (matplotlib, headless): success and AGV per group (paper Fig. 7a/b), the success-vs-speed Pareto
front (Fig. 7c), and the flown paths of chosen trials over the map coloured by speed (Fig. 4b), one panel per stack."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_groups(summary: dict[str, Any], path: Path, mode: str) -> None:
    """Two panels: success rate and AGV per radius group, one bar per stack."""
    plt = _plt()
    groups = summary["groups"][:-1]
    stacks = summary["stacks"]
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    width = 0.8 / max(len(stacks), 1)
    x = np.arange(len(groups))
    for k, s in enumerate(stacks):
        succ = [summary["table"][s][g]["success"] for g in groups]
        agv = [summary["table"][s][g]["agv_m_s"] for g in groups]
        axes[0].bar(x + (k - (len(stacks) - 1) / 2) * width, succ, width, label=s)
        axes[1].bar(x + (k - (len(stacks) - 1) / 2) * width, np.nan_to_num(agv), width, label=s)
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(0, 1.05)
    axes[1].set_ylabel("AGV (m/s)")
    axes[1].set_xticks(x)
    axes[1].set_xticklabels([f"{g}\nTRAV {summary.get('trav', {}).get(g, math.nan):.1f}" if summary.get("trav") else g
                             for g in groups], fontsize=8)
    axes[1].set_xlabel("Poisson radius group (m), denser to the left")
    axes[0].legend(fontsize=8, ncol=min(len(stacks), 4))
    for ax in axes:
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"mavrl bench ({mode}): success and average goal velocity per group", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated in (speed, success), both to maximise, sorted by speed."""
    idx = []
    for i, (v, s) in enumerate(points):
        if not (math.isfinite(v) and math.isfinite(s)):
            continue
        dominated = any((v2 >= v and s2 >= s and (v2 > v or s2 > s)) for j, (v2, s2) in enumerate(points) if j != i
                        and math.isfinite(v2) and math.isfinite(s2))
        if not dominated:
            idx.append(i)
    return sorted(idx, key=lambda i: points[i][0])


def plot_pareto(summary: dict[str, Any], path: Path, mode: str) -> None:
    """Success versus mean speed for every stack and group (small markers) and overall (large), with the front."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 5))
    pts, names = [], []
    for k, s in enumerate(summary["stacks"]):
        color = f"C{k}"
        for g in summary["groups"][:-1]:
            a = summary["table"][s][g]
            ax.plot(a["mean_speed_m_s"], a["success"], "o", color=color, ms=4, alpha=0.4)
        a = summary["table"][s]["all"]
        ax.plot(a["mean_speed_m_s"], a["success"], "o", color=color, ms=10, label=s)
        pts.append((a["mean_speed_m_s"], a["success"]))
        names.append(s)
    front = pareto_front(pts)
    if front:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1, label="Pareto front (overall)")
    ax.set_xlabel("mean speed (m/s)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"mavrl bench ({mode}): success vs mean speed (small: per group)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_trial_paths(world, results: list, path: Path, title: str) -> None:
    """One panel per stack: the trial's path over the map coloured by horizontal speed, start, goal, outcome."""
    plt = _plt()
    from matplotlib.collections import LineCollection

    from sim_bridge.world.plot import draw_world

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n + 1.0, 4.8), squeeze=False)
    x0, x1, y0, y1 = (float(v) for v in np.asarray(world.bounds_xy_m).reshape(-1))
    vmax = max([float(np.nanmax(r.speed_m_s)) for r in results if r.speed_m_s is not None and len(r.speed_m_s)] + [1.0])
    lc = None
    for ax, r in zip(axes[0], results, strict=True):
        draw_world(ax, world)
        p = r.trajectory_enu_m
        if p is not None and len(p) > 1:
            segs = np.stack([p[:-1, :2], p[1:, :2]], axis=1)
            lc = LineCollection(segs, cmap="viridis", linewidths=2.0, norm=plt.Normalize(0.0, vmax))
            lc.set_array(0.5 * (r.speed_m_s[:-1] + r.speed_m_s[1:]))
            ax.add_collection(lc)
        s, g = r.spec.start_enu_m, r.spec.goal_enu_m
        ax.plot(s[0], s[1], "b^", ms=8)
        ax.plot(g[0], g[1], "r*", ms=12)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        m = r.metrics
        ax.set_title(f"{r.spec.stack.name}: {m.outcome}\n{m.mean_speed_m_s:.2f} m/s, {m.mission_time_s:.1f} s", fontsize=8)
        ax.tick_params(labelsize=7)
    if lc is not None:
        fig.colorbar(lc, ax=list(axes[0]), label="horizontal speed (m/s)", shrink=0.8)
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
