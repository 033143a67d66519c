"""One rule for where a model folder is: a --model typed on the command line is relative to the working
directory (fly, dry-run, the bench alike); without one, [policy] model_dir is relative to the package root. The
command prints the folder it loaded with its manifest's sha256, and the flight log records both."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT

from mavrl_deploy.config import PACKAGE_ROOT, load_sim_config

SIM = str(REPO_ROOT / "calibration" / "sim.toml")


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO_ROOT)}


def test_cli_model_is_relative_to_the_working_directory(tmp_path, monkeypatch):
    from mavrl_deploy.model_location import model_dir_for

    monkeypatch.chdir(tmp_path)
    assert model_dir_for("models/default", "models/default") == tmp_path / "models" / "default"
    assert model_dir_for("./m", "models/default") == tmp_path / "m"
    assert model_dir_for(None, "models/default") == PACKAGE_ROOT / "models" / "default"
    assert model_dir_for(None, "/opt/models/x") == Path("/opt/models/x")


@pytest.mark.parametrize("command", ["fly", "dry-run"])
def test_fly_and_dry_run_load_the_working_directory_model(tmp_path, command):
    """A folder ./models/default without a model: both commands refuse it, naming it (the package's own
    models/default, which exists, is not silently flown instead)."""
    here = tmp_path / "models" / "default"
    here.mkdir(parents=True)
    argv = ["fly", "--config", SIM, "--goal", "0", "5", "2", "--log-dir", str(tmp_path / "logs"),
            "--mavlink", "udpin:127.0.0.1:1"] if command == "fly" else ["dry-run", "--lockstep", "--out", str(tmp_path / "o")]
    res = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", *argv, "--model", "models/default"], cwd=tmp_path,
                         env=_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, (res.stdout, res.stderr)
    assert str(here) in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "logs").exists()


def test_loading_prints_the_folder_and_its_manifest_sha256():
    from mavrl_deploy.dryrun import load_policy_and_mpc

    lines: list[str] = []
    policy, _ = load_policy_and_mpc(load_sim_config(), "models/default", lines.append)
    sha = hashlib.sha256((PACKAGE_ROOT / "models" / "default" / "manifest.json").read_bytes()).hexdigest()
    assert lines == [f"model {policy.model_dir} (manifest sha256 {sha})"]
    assert policy.model_dir == (PACKAGE_ROOT / "models" / "default").resolve()


def test_the_log_names_the_model_flown():
    from mavrl_deploy.model_location import model_metadata

    folder = PACKAGE_ROOT / "models" / "default"
    meta = model_metadata(folder)
    assert meta == {"model": str(folder),
                    "model_manifest_sha256": hashlib.sha256((folder / "manifest.json").read_bytes()).hexdigest()}
