"""Bad values on the command line (NaN, inf, negative or zero budgets, out-of-range shares) are argparse's one-line
usage error naming the flag and the value, exit 2, no traceback, and nothing written (no 0-byte flight log)."""

import subprocess
import sys

import pytest
from conftest import REPO_ROOT

SIM = str(REPO_ROOT / "calibration" / "sim.toml")


def _mavrl(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("argv, flag, value", [
    (["fly", "--config", SIM, "--goal", "nan", "10", "2"], "--goal", "nan"),
    (["fly", "--config", SIM, "--goal", "0", "inf", "2"], "--goal", "inf"),
    (["fly", "--config", SIM, "--goal", "0", "10", "1e999"], "--goal", "1e999"),
    (["dry-run", "--goal", "0", "nan", "2"], "--goal", "nan"),
    (["dry-run", "--max-flight-s", "-5"], "--max-flight-s", "-5"),
    (["dry-run", "--max-flight-s", "nan"], "--max-flight-s", "nan"),
    (["sim", "--speed", "0"], "--speed", "0"),
    (["sim", "--speed", "nan"], "--speed", "nan"),
    (["sim", "--duration", "inf"], "--duration", "inf"),
    (["finetune", "--logs", "a.mcap", "--model", "m", "--out", "o", "--held-out-fraction", "1.5"], "--held-out-fraction", "1.5"),
    (["finetune", "--logs", "a.mcap", "--model", "m", "--out", "o", "--vae-batches", "0"], "--vae-batches", "0"),
    (["finetune", "--logs", "a.mcap", "--model", "m", "--out", "o", "--memory-minutes", "nan"], "--memory-minutes", "nan"),
])
def test_bad_value_is_a_usage_error_naming_flag_and_value(tmp_path, argv, flag, value):
    res = _mavrl(*argv, "--log-dir", str(tmp_path / "logs"), cwd=tmp_path) if argv[0] == "fly" else \
        _mavrl(*argv, cwd=tmp_path)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert f"argument {flag}" in last and repr(value) in last, last
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())     # no log folder, no 0-byte log


def test_value_types_accept_what_they_should():
    from mavrl_deploy.commands.argtypes import finite_float, open_fraction, positive_float, positive_int

    assert finite_float("-30.5") == -30.5 and finite_float("1e-07") == 1e-07
    assert positive_float("0.5") == 0.5 and positive_int("3") == 3 and open_fraction("0.2") == 0.2
