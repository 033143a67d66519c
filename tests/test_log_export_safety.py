"""`mavrl log export` never damages the log it reads and never leaves a half-written output; `log info` calls a
file complete only when it ends exactly as the writer finished it."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT

from mavrl_deploy.flightlog.format import MCAP_MAGIC
from mavrl_deploy.flightlog.reader import FlightLogReader


@pytest.fixture(scope="module")
def log_bytes(tmp_path_factory) -> bytes:
    from test_flightlog import _write_flight

    path = tmp_path_factory.mktemp("export") / "flight.mcap"
    _write_flight(path, seconds=1.0)
    return path.read_bytes()


@pytest.fixture
def log(tmp_path, log_bytes) -> Path:
    path = tmp_path / "flight.mcap"
    path.write_bytes(log_bytes)
    return path


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "log", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _refused(res: subprocess.CompletedProcess, *needles: str) -> None:
    assert res.returncode == 1, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    for needle in needles:
        assert needle in res.stderr, (needle, res.stderr)


@pytest.mark.parametrize("out", ["flight.mcap", "./flight.mcap", "link.mcap", "hard.mcap"])
@pytest.mark.parametrize("flag", ["--out", "--depth-npz"])
def test_export_onto_the_log_itself_is_refused_and_the_log_kept(log, flag, out):
    (log.parent / "link.mcap").symlink_to(log.name)
    os.link(log, log.parent / "hard.mcap")
    before = _sha(log)
    _refused(_cli("export", "flight.mcap", flag, out, cwd=log.parent), flag, out, "is the flight log being read")
    assert _sha(log) == before and FlightLogReader(log).summary().complete


@pytest.mark.parametrize("flag", ["--out", "--depth-npz"])
def test_export_into_a_missing_folder_is_a_clear_error(log, flag):
    res = _cli("export", str(log), flag, str(log.parent / "nodir" / "x.out"), cwd=log.parent)
    _refused(res, flag, "nodir", "does not exist")


def test_unknown_topic_is_an_error_and_an_earlier_output_is_kept(log):
    out = log.parent / "state.jsonl"
    out.write_text("what the user exported before\n")
    _refused(_cli("export", str(log), "--topic", "/state", "--topic", "/nope", "--out", str(out), cwd=log.parent),
             "'/nope'", str(log), "/state")
    assert out.read_text() == "what the user exported before\n"


def test_export_replaces_an_output_whole_and_leaves_no_temporary_file(log):
    out, npz = log.parent / "state.jsonl", log.parent / "depth.npz"
    out.write_text("old\n")
    res = _cli("export", str(log), "--topic", "/state", "--out", str(out), "--depth-npz", str(npz), cwd=log.parent)
    assert res.returncode == 0, res.stderr
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert lines and all(line["topic"] == "/state" for line in lines)
    assert np.load(npz)["depth_mm"].ndim == 3
    assert sorted(p.name for p in log.parent.iterdir()) == ["depth.npz", "flight.mcap", "state.jsonl"]


@pytest.mark.parametrize("tail, needle", [
    (b"garbage\n", "trailing data follow the closing magic"),
    (MCAP_MAGIC + b"\x00" * 64, "trailing data follow the closing magic"),
])
def test_trailing_bytes_after_the_footer_are_not_complete(log, tail, needle):
    with open(log, "ab") as f:
        f.write(tail)
    with FlightLogReader(log) as r:
        s = r.summary()
    assert not s.complete and any(needle in str(p) for p in s.problems), s.problems
    res = _cli("info", str(log), cwd=log.parent)
    assert res.returncode == 0 and "INCOMPLETE" in res.stdout and needle in res.stdout


def test_missing_closing_magic_is_not_complete(log, log_bytes):
    log.write_bytes(log_bytes[:-len(MCAP_MAGIC)])
    with FlightLogReader(log) as r:
        s = r.summary()
    assert not s.complete and any("closing MCAP magic is missing" in str(p) for p in s.problems), s.problems


def test_the_finished_log_is_complete(log):
    with FlightLogReader(log) as r:
        assert r.summary().complete and not r.problems


def test_info_into_a_closed_pipe_is_quiet(log):
    proc = subprocess.Popen([sys.executable, "-m", "mavrl_deploy.cli", "log", "export", str(log)], cwd=log.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    proc.stdout.read(10)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(60) != 0 and "Traceback" not in err, err


@pytest.mark.parametrize("command", ["info", "export"])
def test_a_fifo_or_folder_as_the_log_is_refused_without_waiting(tmp_path, command):
    fifo = tmp_path / "flight.mcap"
    os.mkfifo(fifo)
    for path in (fifo, tmp_path):
        _refused(_cli(command, str(path), cwd=tmp_path), str(path), "not a regular file")


def test_log_info_escapes_control_characters_from_the_log(tmp_path):
    from mavrl_deploy.clock import ManualClock
    from mavrl_deploy.flightlog.writer import FlightLogWriter

    path = tmp_path / "hostile.mcap"
    FlightLogWriter(path, ManualClock(0.0), metadata={"name": "drone\x1b[2J\x07"}, threaded=False).close()
    res = _cli("info", str(path), cwd=tmp_path)
    assert res.returncode == 0 and "\x1b" not in res.stdout and "\x07" not in res.stdout, repr(res.stdout)
    assert "name=drone\\x1b[2J\\x07" in res.stdout, res.stdout
