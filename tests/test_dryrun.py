"""`mavrl dry-run`: the daemon and the sim autopilot in two processes over UDP, in real time; SIGKILL and SIGTERM mid-flight.

These run the real command line (`python -m mavrl_deploy.cli dry-run`), which itself starts `mavrl sim` as a
third process. They fly the goal-seeking test model (tests/test_flight.py) on an obstacle-free map with the
goal straight ahead, so arrival is required, and a 212x120 camera so the sim renders in real time on a
loaded 2-core machine.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_flight import build_models, mission_goal, small_config

from mavrl_deploy.config import PACKAGE_ROOT, load_config
from mavrl_deploy.dryrun import config_to_toml
from mavrl_deploy.flightlog.format import MPC_SETPOINT_KINDS
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.flightlog.schemas import TOPICS


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    """(config file, world file, cfg, world) for an obstacle-free dry run."""
    from sim_bridge.world.generator import generate_world

    base = tmp_path_factory.mktemp("dry")
    cfg = small_config()
    cfg_path = base / "small.toml"
    cfg_path.write_text(config_to_toml(cfg))
    world = generate_world(1, obstacle_free=True)
    world_path = base / "empty.json"
    world.save(world_path)
    return cfg_path, world_path, cfg, world


def dry_run_cmd(mission, model: Path, out: Path, ahead_m: float) -> list[str]:
    cfg_path, world_path, cfg, world = mission
    goal = mission_goal(world, cfg, ahead_m)
    return [sys.executable, "-m", "mavrl_deploy.cli", "dry-run", "--world", str(world_path), "--config", str(cfg_path),
            "--model", str(model), "--out", str(out), "--goal", *(f"{g:.3f}" for g in goal)]


def env() -> dict:
    return dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT))


def wait_for_text(path: Path, text: str, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise AssertionError(f"dry-run exited ({proc.returncode}) before {text!r}:\n{proc.stdout.read()}")
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in {path} within {timeout_s} s")


def stop_sim(out: Path) -> None:
    pid_file = out / "sim.pid"
    if pid_file.is_file():
        try:
            os.kill(int(pid_file.read_text()), signal.SIGTERM)
        except ProcessLookupError:
            pass


def test_config_toml_round_trip(tmp_path):
    cfg = small_config(brake_timeout_s=2.5)
    path = tmp_path / "c.toml"
    path.write_text(config_to_toml(cfg))
    assert load_config(path) == cfg


def test_missing_model_says_what_to_do(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "dry-run", "--model", str(tmp_path / "none"),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, env=env(), timeout=120)
    assert r.returncode == 1
    assert "mavrl export --checkpoint models/default/torch --out models/default" in r.stderr
    assert "--model DIR" in r.stderr


# Two real-time processes on a 2-core machine: a neighbour that takes the CPU for a few hundred ms
# starves the 100 Hz loop (the failure the starvation failsafe makes graceful: tests/test_loop_starvation.py).
# Rerun, and count it, rather than loosen the 50 Hz and arrival requirements.
@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.flaky(reruns=2)
def test_two_process_mission_takeoff_goal_landing(flight_models, mission, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run(dry_run_cmd(mission, flight_models["goal"], out, 3.0), capture_output=True, text=True, env=env(),
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "outcome: arrived" in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "arrived" and summary["final_phase"] == "done"
    assert (out / "trajectory.png").stat().st_size > 10_000
    sim_log = (out / "sim.log").read_text()
    assert "Takeoff detected" in sim_log and "Disarmed by landing" in sim_log and "Crash" not in sim_log
    with FlightLogReader(out / "flight.mcap") as reader:
        s = reader.summary()
        events = {e["code"]: e["t_s"] for e in reader.events()}
        rate_t = np.array([m.payload["t_s"] for m in reader.messages(["/setpoint"]) if m.payload["kind"] in MPC_SETPOINT_KINDS
                           and events["takeoff_done"] < m.payload["t_s"] < events["goal_reached"]])
        ended = [m.payload["message"] for m in reader.messages(["/log"]) if "flight ended" in m.payload["message"]]
    assert s.complete and set(TOPICS) <= set(s.topics), set(TOPICS) - set(s.topics)
    # Real time on a shared machine: the loop must hold at least a 50 Hz floor (configured 100 Hz).
    assert len(rate_t) / (events["goal_reached"] - events["takeoff_done"]) >= 50.0
    assert np.max(np.diff(rate_t)) < 0.25     # never a gap near PX4's 1 s offboard-loss timeout
    # between ticks the loop took the telemetry in as it came (flight/realtime.py IdleWait): most bursts, not the ticks
    stats = dict(kv.split("=", 1) for kv in ended[0].split("; ", 1)[1].split(", "))
    assert int(stats["ingests"]) > 0.3 * int(stats["ticks"]), stats
    # and warmed the policy's graphs before (nearly) every policy tick
    assert int(stats["primes"]) >= 0.8 * int(stats["policy_steps"]) > 0, stats



def test_free_udp_port_is_bindable_and_below_the_ephemeral_range():
    """The sim binds port 0 before the link binds this one: an ephemeral port could be handed to the sim first."""
    import socket

    from mavrl_deploy.dryrun import _ephemeral_port_low, free_udp_port

    ports = {free_udp_port() for _ in range(20)}
    assert all(1024 <= p < _ephemeral_port_low() for p in ports) and len(ports) > 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", ports.pop()))

@pytest.mark.integration
@pytest.mark.parametrize("autopilot_args", [[], ["--autopilot", "ardupilot"],
                                            ["--autopilot", "ardupilot", "--ardupilot-mode", "GUIDED_NOGPS"]],
                         ids=["px4", "ardupilot-GUIDED", "ardupilot-GUIDED_NOGPS"])
def test_lockstep_dry_run_flies_the_same_mission_in_one_process(flight_models, mission, tmp_path, autopilot_args):
    """`mavrl dry-run --lockstep`: the sim in the daemon's process, stepped while the loop waits; the same outputs
    (summary, plot, a complete log with every topic) and no sim process; on PX4 and ArduPilot (both modes)."""
    out = tmp_path / "lockstep"
    r = subprocess.run(dry_run_cmd(mission, flight_models["goal"], out, 3.0) + ["--lockstep"] + autopilot_args,
                       capture_output=True, text=True, env=env(), timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "outcome: arrived" in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "arrived" and summary["final_phase"] == "done"
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert not (out / "sim.log").exists() and not (out / "sim.pid").exists()
    with FlightLogReader(out / "flight.mcap") as reader:
        s = reader.summary()
        codes = [e["code"] for e in reader.events()]
    assert s.complete and set(TOPICS) <= set(s.topics), set(TOPICS) - set(s.topics)
    assert codes.index("takeoff_done") < codes.index("goal_reached") < codes.index("landed")
    # The model flown is printed and logged by folder and manifest sha256 (model_location.py).
    sha = hashlib.sha256((flight_models["goal"] / "manifest.json").read_bytes()).hexdigest()
    assert f"(manifest sha256 {sha})" in r.stdout
    assert any(m.get("model_manifest_sha256") == sha for m in s.metadata.values()), s.metadata


@pytest.mark.slow
@pytest.mark.integration
def test_sigkill_log_reads_to_last_flushed_second(flight_models, mission, tmp_path):
    out = tmp_path / "kill"
    proc = subprocess.Popen(dry_run_cmd(mission, flight_models["goal"], out, 20.0), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env())
    try:
        wait_for_text(out / "sim.log", "Takeoff detected", 120.0, proc)
        time.sleep(3.0)
        t_kill = time.monotonic()        # the flight log's clock (MonotonicClock) on this host
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        stop_sim(out)
    flush_s = small_config().logging.flush_period_s
    with FlightLogReader(out / "flight.mcap") as reader:
        s = reader.summary()
        codes = [e["code"] for e in reader.events()]
    assert not s.complete                          # no footer: the writer died
    assert "takeoff_done" in codes or "armed" in codes
    # Everything up to the last flush (<= flush_period_s before the kill) is readable; 0.5 s slack for a loaded machine.
    assert s.end_s >= t_kill - flush_s - 0.5, (s.end_s, t_kill)
    assert {"/telemetry", "/setpoint", "/supervisor/event", "/loop_timing"} <= set(s.topics)


@pytest.mark.slow
@pytest.mark.integration
def test_sigterm_mid_flight_lands_and_closes_log(flight_models, mission, tmp_path):
    out = tmp_path / "term"
    proc = subprocess.Popen(dry_run_cmd(mission, flight_models["goal"], out, 20.0), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env())
    try:
        wait_for_text(out / "sim.log", "Takeoff detected", 120.0, proc)
        time.sleep(3.0)
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        stop_sim(out)
    assert proc.returncode == 1, stdout          # not arrived: landed on the way
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_phase"] == "done"
    assert any("abort_requested: SIGTERM" in e for e in summary["events"])
    assert "Disarmed by landing" in (out / "sim.log").read_text()
    with FlightLogReader(out / "flight.mcap") as reader:
        assert reader.summary().complete


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("mode", ["GUIDED", "GUIDED_NOGPS"])
def test_ardupilot_dry_run_arrives_on_world_0(tmp_path, mode):
    """`mavrl dry-run --lockstep --autopilot ardupilot [--ardupilot-mode GUIDED_NOGPS]` with the shipped model on the
    default world 0 (152 obstacles): arrives, lands and disarms on the simulated ArduCopter."""
    out = tmp_path / "world0"
    # The dialect's flight without the proximity guard: with it, the GUIDED flight stalls braking in front of
    # trunks and times out (the guard's own flights are tests/test_proximity_flight.py; its tuning is open).
    from mavrl_deploy.config import SIM_CONFIG_PATH

    config = tmp_path / "sim-no-guard.toml"
    config.write_text(Path(SIM_CONFIG_PATH).read_text() + "\n[safety]\nproximity_guard = false\n")
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "dry-run", "--lockstep", "--world", "0", "--out",
                        str(out), "--autopilot", "ardupilot", "--ardupilot-mode", mode, "--config", str(config)],
                       capture_output=True, text=True, env=env(), timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "arrived" and summary["final_phase"] == "done", summary
