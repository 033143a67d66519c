"""Run-directory plumbing shared by the training stages: logging, stage markers, CSV curves, PNG plots, JSON state."""

from __future__ import annotations

import csv
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

LOG = logging.getLogger("mavrl.train")


def setup_logging(run_dir: Path) -> None:
    """Log to stdout and to run_dir/train.log (appending, so a resumed run keeps one log)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger("mavrl")
    if any(getattr(h, "_mavrl_path", None) == str(run_dir) for h in root.handlers):
        return
    for h in list(root.handlers):
        root.removeHandler(h)
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%Y-%m-%d %H:%M:%S")
    fh = logging.FileHandler(run_dir / "train.log")
    fh.setFormatter(fmt)
    fh._mavrl_path = str(run_dir)  # type: ignore[attr-defined]
    sh = logging.StreamHandler(sys.stdout)
    sh.setFormatter(fmt)
    sh._mavrl_path = str(run_dir)  # type: ignore[attr-defined]
    root.addHandler(fh)
    root.addHandler(sh)
    root.setLevel(logging.INFO)


def write_json(path: Path, obj: Any) -> None:
    """Atomic JSON write (a killed process leaves the old file or the new one, never half of one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def read_json(path: Path, default: Any = None) -> Any:
    if not path.is_file():
        return default
    return json.loads(path.read_text())


def stage_done(stage_dir: Path) -> bool:
    """True when the stage wrote its DONE marker (the chained command skips it)."""
    return (stage_dir / "DONE").is_file()


def mark_done(stage_dir: Path, summary: dict[str, Any]) -> None:
    write_json(stage_dir / "DONE", summary)


def append_csv(path: Path, row: dict[str, Any]) -> None:
    """Append one row; the header is written with the first row (all rows of one file share its keys)."""
    new = not path.is_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row.keys()), extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def read_csv(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open() as f:
        rows = []
        for r in csv.DictReader(f):
            out = {}
            for k, v in r.items():
                try:
                    out[k] = float(v)
                except (TypeError, ValueError):
                    out[k] = float("nan")
            rows.append(out)
        return rows


def plot_curves(csv_path: Path, png_path: Path, x_key: str, y_keys: list[str], title: str) -> None:
    """One PNG with a panel per y key against x_key (matplotlib, headless)."""
    rows = read_csv(csv_path)
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in y_keys if k in rows[0]]
    if not keys:
        return
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 2.2 * len(keys)), sharex=True, squeeze=False)
    xs = [r[x_key] for r in rows]
    for ax, k in zip(axes[:, 0], keys, strict=True):
        ax.plot(xs, [r[k] for r in rows], lw=1.2)
        ax.set_ylabel(k, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(x_key)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = png_path.with_name(f".{png_path.stem}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)
