"""MODEL_CARD.md of an exported model folder: what it is, how it was trained and evaluated."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mavrl_deploy.manifest import (
    RECON_TERM_NAMES,
    Manifest,
)

EVAL_FILES_MD_JSON_CSV = ("eval.md", "eval.json", "eval.csv")


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (dict, list)):
        return "`" + json.dumps(v, sort_keys=True) + "`"
    return str(v)


def _eval_section(checkpoint_dir: Path) -> list[str]:
    """The checkpoint's evaluation (learning.evaluate writes eval.md and eval.json beside it), as Markdown."""
    lines = ["## Measured success rates", ""]
    # learning.pipeline.publish puts eval.md / eval.json beside the torch/ folder it fills, so look there too.
    where = next((d for d in (checkpoint_dir, checkpoint_dir.parent)
                  if any((d / f).is_file() for f in EVAL_FILES_MD_JSON_CSV)), checkpoint_dir)
    md, js, csv = (where / f for f in EVAL_FILES_MD_JSON_CSV)
    if md.is_file():
        return lines + [f"From `{md.name}` of the checkpoint:", "", md.read_text(encoding="utf-8").strip(), ""]
    if js.is_file():
        data = json.loads(js.read_text(encoding="utf-8"))
        groups = data.get("groups") if isinstance(data, dict) else None
        if isinstance(groups, dict) and groups:
            keys = list(dict.fromkeys(k for g in groups.values() if isinstance(g, dict) for k in g))
            lines += [f"From `{js.name}` of the checkpoint:", "", "| group | " + " | ".join(keys) + " |",
                      "|---|" + "---|" * len(keys)]
            lines += ["| " + name + " | " + " | ".join(_fmt_value(g.get(k, "")) for k in keys) + " |"
                      for name, g in groups.items() if isinstance(g, dict)]
            return lines + [""]
    if csv.is_file():
        rows = [[c.strip() for c in r.split(",")] for r in csv.read_text(encoding="utf-8").strip().splitlines() if r.strip()]
        if rows:
            lines += [f"From `{csv.name}` of the checkpoint:", "", "| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
            return lines + ["| " + " | ".join(r) + " |" for r in rows[1:]] + [""]
    return lines + ["No evaluation table in the checkpoint folder: this model's success rates were not measured.", ""]


def _actor_origin(training: object) -> str:
    """How the actor was trained, from the checkpoint's training record."""
    if isinstance(training, dict) and training.get("stage") == "imitation":
        return "actor (trained by imitation of a privileged map-aware expert, DAgger: `docs/training.md`)"
    return "PPO actor"


def write_model_card(path: Path, manifest: Manifest, checkpoint_dir: Path) -> None:
    """MODEL_CARD.md from the checkpoint's config, its evaluation table (if any) and the export's parity."""
    cfg = manifest.training_config
    training = cfg.get("training", {})
    is_random = isinstance(training, dict) and training.get("kind") == "random"
    net = cfg.get("network", {})
    terms = ", ".join(f"{n} {'on' if t else 'off'}" for n, t in zip(RECON_TERM_NAMES, manifest.memory.recon_terms, strict=True))
    lines = [f"# Model card: {manifest.name}", ""]
    if is_random:
        lines += ["**Random weights** (a seeded, untrained checkpoint): for tests and benchmarks only. It does not fly.", ""]
    lines += [
        "MAVRL obstacle avoidance (paper §III): a VAE encodes each 256x256 depth image to 64 numbers, a single-layer "
        f"LSTM ({manifest.memory.hidden_dim} hidden) turns the sequence and the state x_t into the memory latent z_t, "
        f"and a deterministic {_actor_origin(training)} maps [z_t, x_t] to a heading-frame acceleration and yaw rate.",
        "",
        "## What it was trained on",
        "",
        "| key | value |",
        "|---|---|",
    ]
    items = training.items() if isinstance(training, dict) else [("training", training)]
    lines += [f"| {k} | {_fmt_value(v)} |" for k, v in items] or ["| (none recorded) | |"]
    lines += [
        "",
        f"Network: {_fmt_value(net)}. Memory horizon T = {manifest.memory.horizon_steps} policy steps "
        f"({manifest.memory.horizon_steps * manifest.policy_period_s:g} s at {manifest.policy_period_s:g} s per step); "
        f"reconstruction terms (Eq. 2): {terms}. State vector: {manifest.x_t.get('version', 'unversioned')}.",
        f"Training config sha256: `{manifest.training_config_sha256}`.",
        "",
    ]
    lines += _eval_section(checkpoint_dir)
    p = manifest.parity
    lines += [
        "## Export check",
        "",
        f"ONNX opset {manifest.opset}. torch vs ONNX Runtime over {p.get('sequences')} sequences ({p.get('source')}) of "
        f"{p.get('steps')} steps with the LSTM state carried: max |action error| = {p.get('max_abs_action_error', 0):.2e} "
        f"(tolerance {p.get('tolerance')}), max |z_t error| = {p.get('max_abs_z_t_error', 0):.2e}.",
        "",
        "## Known limits",
        "",
        "- Trained in simulation with yaw-only kinematics (paper Eq. 3): the training camera is always level, while a "
        "real drone pitches about 22 degrees at 4 m/s^2 (see `policy.gravity_align`).",
        "- Depth comes from a simulated camera with a stereo-like error model; real D435i noise, holes and filtering differ.",
        "- Reconstructions of the future (t+T) are the least accurate (paper Fig. 2b); a term trained off is not meaningful.",
        f"- Actions are tanh-bounded to act_max = {list(manifest.action.scale)} (m/s^2, m/s^2, m/s^2, rad/s); the MPC "
        "and the safety limits bound what the drone does with them.",
        "- Trained with a policy step of "
        f"{manifest.policy_period_s:g} s: running it at another rate changes what the memory horizon means.",
        "",
    ]
    if manifest.parent_model:
        lines += [f"Fine-tuned from `{manifest.parent_model.get('name')}` "
                  f"(manifest sha256 `{manifest.parent_model.get('manifest_sha256', '?')}`).", ""]
    path.write_text("\n".join(lines), encoding="utf-8")
