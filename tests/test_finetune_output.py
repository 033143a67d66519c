"""`mavrl finetune --out`: never over, around or inside what the run reads, checked before any training; and
`--overwrite` replaces only a model folder mavrl finetune wrote, with nothing the user added in it. A relative
--out works (it used to fail in the export, after the training)."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
from test_finetune import logs, parent_model, tiny  # noqa: F401 - module-scoped fixtures shared with test_finetune

from mavrl_deploy.cli import main

FAST = ["--preset", "tiny", "--no-progress", "--fused", "never", "--vae-batches", "2", "--memory-batches", "2"]


def _tree(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _finetune(log_paths, model, out, run, *extra) -> int:
    return main(["finetune", "--logs", *map(str, log_paths), "--model", str(model), "--out", str(out),
                 "--run-dir", str(run), *FAST, *extra])


@pytest.fixture
def workspace(tmp_path, parent_model, logs):  # noqa: F811
    """A user's folder: models/parent (the parent, copied) and flights/ (the logs, copied)."""
    models = tmp_path / "models"
    shutil.copytree(parent_model, models / "parent")
    flights = tmp_path / "flights"
    flights.mkdir()
    copies = [Path(shutil.copy2(p, flights / p.name)) for p in logs]
    return tmp_path, models / "parent", copies


@pytest.mark.parametrize("out_of, needle", [
    ("flights", "contains --logs"),
    ("models", "contains --model"),
    ("root", "contains --model"),
    ("inside-parent", "is inside --model"),
])
def test_out_around_or_inside_an_input_is_refused_before_training(workspace, capsys, out_of, needle):
    root, parent, flight_logs = workspace
    out = {"flights": root / "flights", "models": root / "models", "root": root,
           "inside-parent": parent / "tuned"}[out_of]
    before = _tree(root)
    run = root.parent / f"run-{out_of}"
    assert _finetune(flight_logs, parent, out, run, "--overwrite") == 1
    err = capsys.readouterr().err
    assert needle in err and str(out) in err, err
    assert _tree(root) == before                        # nothing deleted, nothing added
    assert not (run / "stage1_vae").exists()            # refused before any training


def test_overwrite_refuses_a_folder_finetune_did_not_write(workspace, capsys):
    root, parent, flight_logs = workspace
    mine = root / "notes"
    mine.mkdir()
    (mine / "flight-plan.txt").write_text("my notes\n")
    assert _finetune(flight_logs, parent, mine, root.parent / "run-notes", "--overwrite") == 1
    err = capsys.readouterr().err
    assert "--overwrite replaces only a model folder written by mavrl finetune" in err and "no readable" in err, err
    assert (mine / "flight-plan.txt").read_text() == "my notes\n"
    # An exported model that finetune did not write (the parent's own kind) is not replaced either.
    other = root / "exported"
    shutil.copytree(parent, other)
    assert _finetune(flight_logs, parent, other, root.parent / "run-exported", "--overwrite") == 1
    assert "no fine-tuning record" in capsys.readouterr().err
    assert _tree(other) == _tree(parent)


@pytest.mark.slow
def test_relative_out_then_overwrite_of_our_own_output(workspace, capsys, monkeypatch):
    root, parent, flight_logs = workspace
    monkeypatch.chdir(root)
    assert _finetune(flight_logs, "models/parent", "models/tuned", "runs/tuned") == 0, capsys.readouterr().err
    out = root / "models" / "tuned"
    assert (out / "manifest.json").is_file()
    first = _tree(out)
    # A file the user adds makes the folder theirs: --overwrite refuses it and keeps everything.
    (out / "my-notes.txt").write_text("flown on the 3rd\n")
    assert _finetune(flight_logs, "models/parent", "models/tuned", "runs/tuned2", "--overwrite") == 1
    assert "holds files its manifest does not list (my-notes.txt)" in capsys.readouterr().err
    assert (out / "my-notes.txt").exists() and {k: v for k, v in _tree(out).items() if k != "my-notes.txt"} == first
    (out / "my-notes.txt").unlink()
    assert _finetune(flight_logs, "models/parent", "models/tuned", "runs/tuned3", "--overwrite") == 0, \
        capsys.readouterr().err
    assert (out / "manifest.json").is_file() and sorted(p.name for p in (root / "models").iterdir()) == ["parent", "tuned"]
    assert all(p.is_file() for p in flight_logs)
