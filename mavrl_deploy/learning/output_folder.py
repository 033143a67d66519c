"""Where `mavrl finetune` may write its model: never over or inside what it reads, and `--overwrite` replaces only
a model folder that `mavrl finetune` itself wrote (its manifest carries the fine-tuning record and lists every
file in the folder), so nothing the user put there is ever deleted."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class OutputFolderError(ValueError):
    """--out would overwrite, contain or sit inside one of the command's inputs, or is not ours to replace."""


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or inner.is_relative_to(outer)


def check_output_folder(out_dir: Path, inputs: Iterable[tuple[str, Path | None]], overwrite: bool) -> None:
    """Refuse an --out that is, holds or lies inside an input ((flag, path) pairs: ("--model", the parent
    folder), ("--logs", each log) ...), or an existing non-empty one that is not a model folder mavrl finetune wrote
    (with overwrite) or any non-empty one (without)."""
    out = Path(out_dir).absolute().resolve()
    for name, path in inputs:
        if path is None:
            continue
        p = Path(path).absolute().resolve()
        if out == p:
            raise OutputFolderError(f"--out {out_dir} is {name} {path} itself; write the fine-tuned model to a new folder")
        if _within(p, out):
            raise OutputFolderError(f"--out {out_dir} contains {name} {path}; replacing it would delete that input: "
                                    "choose a folder that holds none of the inputs")
        if name == "--model" and _within(out, p):
            raise OutputFolderError(f"--out {out_dir} is inside {name} {path}: that would change the parent model; "
                                    "write the fine-tuned model to a folder outside it")
    if not out.exists():
        return
    if not out.is_dir():
        raise OutputFolderError(f"{out_dir}: exists and is not a folder; choose another --out")
    if not any(out.iterdir()):
        return
    if not overwrite:
        raise OutputFolderError(f"{out_dir}: exists and is not empty; choose another --out or pass --overwrite")
    problem = foreign_content(out)
    if problem:
        raise OutputFolderError(f"{out_dir}: --overwrite replaces only a model folder written by mavrl finetune, and "
                                f"this one {problem}; move it away or choose another --out")


def foreign_content(folder: Path) -> str | None:
    """Why `folder` is not a model folder mavrl finetune wrote, as a clause ("holds notes.txt, ..."), or None."""
    from mavrl_deploy.manifest import MANIFEST_FILE, ManifestError, read_manifest

    try:
        m = read_manifest(folder)
    except ManifestError:
        return f"has no readable {MANIFEST_FILE}"
    if "finetune" not in m.extra:
        return f"was not written by mavrl finetune (its {MANIFEST_FILE} has no fine-tuning record)"
    listed = set(m.files) | {MANIFEST_FILE}
    present = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir() or p.is_symlink()}
    extra = sorted(present - listed)
    if extra:
        shown = ", ".join(extra[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
        return f"holds files its manifest does not list ({shown})"
    return None
