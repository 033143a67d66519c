"""The resumable-training skeleton shared by stages 3 and 4 and both fine-tuning stages.

A stage trains in batches against budgets (batches, wall minutes summed over resumes, validations
without improvement); at every validation it writes its whole state (model, optimiser, counters,
RNG) atomically to train_state.pt, so a killed run resumes where it validated last, and the best
weights so far to their own file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

STATE_FILE = "train_state.pt"


def state_path(stage_dir: Path) -> Path:
    return stage_dir / STATE_FILE


def save_train_state(stage_dir: Path, module: torch.nn.Module, opt, st: dict, rng: np.random.Generator) -> None:
    """Model + optimiser + counters + RNG, written through a temporary file and a rename."""
    tmp = stage_dir / ".train_state.tmp.pt"
    torch.save({"model": module.state_dict(), "optimizer": opt.state_dict(), "state": st, "rng": rng.bit_generator.state}, tmp)
    tmp.replace(state_path(stage_dir))


def load_train_state(stage_dir: Path, module: torch.nn.Module, opt, rng: np.random.Generator) -> dict[str, Any] | None:
    """Restore model, optimiser and RNG from train_state.pt and return the counters; None without a saved state."""
    path = state_path(stage_dir)
    if not path.is_file():
        return None
    saved = torch.load(path, map_location="cpu", weights_only=False)
    module.load_state_dict(saved["model"])
    opt.load_state_dict(saved["optimizer"])
    rng.bit_generator.state = saved["rng"]
    return saved["state"]


def save_weights(module: torch.nn.Module, path: Path, fp32: bool = False) -> None:
    """The module's state_dict (detached copies; fp32 tensors if asked), written through a temporary file."""
    tmp = path.with_name(f".{path.name}.tmp")
    if fp32:
        weights = {k: v.detach().to(torch.float32).contiguous().clone() for k, v in module.state_dict().items()}
    else:
        weights = {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}
    torch.save(weights, tmp)
    tmp.replace(path)


def budget_stop(st: dict, max_batches: int, max_minutes: float, patience: int, elapsed_s: float) -> str:
    """Why training stops now ("" to go on): `patience` validations without improvement (st["bad"]), the batch
    budget (st["batches"]) or the wall-clock budget."""
    if st["bad"] >= patience:
        return f"early stop: {patience} validations without improvement"
    if st["batches"] >= max_batches:
        return f"max_batches {max_batches}"
    if elapsed_s >= max_minutes * 60.0:
        return f"max_minutes {max_minutes:g}"
    return ""
