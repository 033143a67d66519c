"""The reconstruction figure and the Table II lines and markdown of a fine-tune."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavrl_deploy.learning.finetune.packing import Packed
from mavrl_deploy.learning.recon_errors import TERM_NAMES


def plot_reconstructions(path: Path, val: Packed, targets: np.ndarray, horizon: int, before: dict, after: dict,
                         n: int = 4) -> None:
    """Paper Fig. 2b style: per row one held-out tick; original and reconstructed (parent, fine-tuned) past and current."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terms = [t for t in ("past", "current", "future") if t in before["examples"] and t in after["examples"]]
    n = min(n, len(targets), *(len(before["examples"][t]) for t in terms))
    rows = np.linspace(0, n - 1, n).astype(int)
    shift = {"past": -horizon, "current": 0, "future": horizon}
    label = {"past": f"I(t-{horizon})", "current": "I(t)", "future": f"I(t+{horizon})"}
    cols = [(t, kind) for t in terms for kind in ("original", "parent", "fine-tuned")]
    fig, axes = plt.subplots(n, len(cols), figsize=(1.9 * len(cols), 1.95 * n), squeeze=False)
    for r, k in enumerate(rows):
        for c, (t, kind) in enumerate(cols):
            if kind == "original":
                img = val.images[targets[k] + shift[t]]
            else:
                img = (before if kind == "parent" else after)["examples"][t][k]
            ax = axes[r, c]
            ax.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{label[t]} {kind}", fontsize=8)
    fig.suptitle("held-out reconstructions from the LSTM latent z_t: original, parent model, fine-tuned", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)


def error_lines(before: dict[str, tuple[float, float]], after: dict[str, tuple[float, float]]) -> list[str]:
    """`finetune_<term>_err_before=` / `_after=` / `_drop_pct=` (and the stds) for every trained term."""
    lines = []
    for n in TERM_NAMES:
        if n in before and n in after:
            b, a = before[n][0], after[n][0]
            lines += [f"finetune_{n}_err_before={b:.2f}", f"finetune_{n}_err_before_std={before[n][1]:.2f}",
                      f"finetune_{n}_err_after={a:.2f}", f"finetune_{n}_err_after_std={after[n][1]:.2f}",
                      f"finetune_{n}_err_drop_pct={100.0 * (b - a) / b if b > 0 else 0.0:.1f}"]
    return lines


def table2_markdown(before: dict, after: dict, horizon: int, n_targets: int, n_flights: int) -> str:
    label = {"past": f"I_t-{horizon}", "current": "I_t", "future": f"I_t+{horizon}"}
    lines = [f"Held-out reconstruction error of the LSTM latent ({n_targets} targets over {n_flights} held-out flight(s); "
             "per-image mean absolute error in grey levels 0-255, mean +- std over images, paper Table II format)", "",
             "| image | parent | fine-tuned | change |", "|---|---|---|---|"]
    for n in TERM_NAMES:
        if n in before and n in after:
            b, a = before[n], after[n]
            lines.append(f"| {label[n]} | {b[0]:.2f} +- {b[1]:.2f} | {a[0]:.2f} +- {a[1]:.2f} | "
                         f"{100.0 * (a[0] - b[0]) / b[0]:+.1f}% |")
        else:
            lines.append(f"| {label[n]} | not trained (lambda = 0) | | |")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class FinetuneReport:
    """What run_finetune did and measured."""

    out_dir: Path
    run_dir: Path
    before: dict[str, tuple[float, float]]     # Table II of the parent on the held-out flights
    after: dict[str, tuple[float, float]]      # and of the fine-tuned encoder + LSTM
    n_targets: int
    train_flights: tuple[str, ...]
    held_out_flights: tuple[str, ...]
    train_steps: int
    held_out_steps: int
    minutes: float                             # wall time of reading + both stages (not the export)
    figure: Path
    lines: tuple[str, ...] = field(default_factory=tuple)
