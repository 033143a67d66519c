"""SIGKILL and SIGTERM of a real `mavrl fly` process mid-flight, against the real-time sim bridge in this process.

`sim_bridge.server.SimServer` runs the PX4-like autopilot (its own thread, UDP) and the camera (a child process,
Unix socket); `python -m mavrl_deploy.cli fly` flies the goal-seeking test model against it. In the avoid phase:
- SIGKILL: nothing of ours runs any more; the autopilot's offboard-loss failsafe (COM_OF_LOSS_T = 1 s, then
  COM_OBL_RC_ACT = Position: docs/px4.md) takes over and holds, and the flight log (no footer: the writer
  died) reads up to its last flush (logging.flush_period_s) before the kill;
- SIGTERM: the daemon lands (AUTO.LAND), disarms, exits 0 and closes the log (complete, with a footer).
Both print the time from the signal to the safe state (hovering in the failsafe / landed and disarmed).
(tests/test_dryrun.py kills and terminates a `mavrl dry-run` process the same way; tests/test_notify.py checks
the systemd side of SIGTERM.)
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from test_faults_harness import build_models, mission_goal, report, small_config

from mavrl_deploy.config import PACKAGE_ROOT
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.outcome import EXIT_SIGNAL

pytestmark = pytest.mark.integration
AVOID_BEFORE_SIGNAL_S = 1.5


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


def fly_until_avoid(flight_models, tmp_path, sig: int):
    """Start the sim server and `mavrl fly`, send `sig` AVOID_BEFORE_SIGNAL_S into the avoid phase; then watch the
    sim for 8 s (SIGTERM: until the daemon exits). Returns (output, returncode, the server's autopilot, t_signal
    (sim s), samples, log dir, t_kill (monotonic s), cfg)."""
    from mavrl_deploy.dryrun import config_to_toml, free_udp_port
    from sim_bridge.server import SimServer
    from sim_bridge.world.generator import generate_world

    cfg = small_config()
    world = generate_world(1, obstacle_free=True)
    port = free_udp_port()
    server = SimServer(cfg, world, listen=("127.0.0.1", 0), send_to=("127.0.0.1", port),
                       camera_address=f"unix:{tmp_path / 'cam.sock'}")
    cfg_path = tmp_path / "small.toml"
    cfg_path.write_text(config_to_toml(cfg))
    goal = mission_goal(world, cfg, 25.0)
    log_dir = tmp_path / "logs"
    server.start()
    ap = server.autopilot
    proc = subprocess.Popen([sys.executable, "-m", "mavrl_deploy.cli", "fly", "--config", str(cfg_path),
                             "--mavlink", f"udpin:127.0.0.1:{port}", "--camera", server.camera_address,
                             "--model", str(flight_models["goal"]), "--log-dir", str(log_dir),
                             "--goal", *(f"{g:.3f}" for g in goal)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT)))
    samples = []
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 150
        t_avoid = None
        while time.monotonic() < deadline:
            assert proc.poll() is None, "".join(lines)
            if t_avoid is None and any("-> avoid: takeoff_done" in line for line in list(lines)):
                t_avoid = time.monotonic()          # the daemon says the policy flies
            if t_avoid is not None and time.monotonic() - t_avoid >= AVOID_BEFORE_SIGNAL_S:
                break
            time.sleep(0.02)
        assert t_avoid is not None, "the flight never reached the avoid phase:\n" + "".join(lines)
        t_kill = time.monotonic()         # the flight log's clock (MonotonicClock) on this host
        t_signal = ap.time_s
        proc.send_signal(sig)
        end = time.monotonic() + 8.0
        while time.monotonic() < end or (sig == signal.SIGTERM and proc.poll() is None and time.monotonic() < end + 40):
            st = ap.state
            samples.append((ap.time_s, ap.armed, st.pos_enu_m.copy(), st.vel_enu_m_s.copy(), ap.mode, ap.failsafe))
            time.sleep(0.02)
        proc.wait(timeout=60)
        reader.join(timeout=5)
        return "".join(lines), proc.returncode, ap, t_signal, samples, log_dir, t_kill, cfg
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        server.close()


@pytest.mark.slow
def test_sigkill_mid_flight_the_autopilot_failsafe_holds_and_the_log_reads_to_the_last_flush(flight_models, tmp_path):
    from sim_bridge.px4.modes import MODE_POSCTL

    out, rc, ap, t_sig, samples, log_dir, t_kill, cfg = fly_until_avoid(flight_models, tmp_path, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert ap.crash is None, ap.crash
    failsafe = [(t, text) for t, _, text in ap.statustexts if text == "Failsafe activated" and t > t_sig]
    assert failsafe, ap.statustexts
    t_fs = failsafe[0][0] - t_sig
    assert 0.9 <= t_fs <= ap.params["COM_OF_LOSS_T"] + 0.4, t_fs       # COM_OF_LOSS_T after our last setpoint
    t_end, armed, pos, vel, mode, fs = samples[-1]
    assert armed and fs and mode == MODE_POSCTL and pos[2] > 1.0 and np.linalg.norm(vel[:2]) < 0.5, samples[-1]
    t_hover = next(t for t, a, p, v, m, f in samples if t > t_sig + t_fs and f and np.hypot(*v[:2]) < 0.3)
    report("sigkill_failsafe_activated", t_fs)
    report("sigkill_hover", t_hover - t_sig)
    (log,) = list(log_dir.glob("*.mcap"))
    with FlightLogReader(log) as reader:
        s = reader.summary()
        codes = [e["code"] for e in reader.events()]
    assert not s.complete and "takeoff_done" in codes
    # Readable up to the last flush before the kill; 0.5 s slack for a loaded machine (as tests/test_dryrun.py).
    assert s.end_s >= t_kill - cfg.logging.flush_period_s - 0.5, (s.end_s, t_kill)


@pytest.mark.slow
def test_sigterm_mid_flight_lands_disarms_and_closes_the_log(flight_models, tmp_path):
    out, rc, ap, t_sig, samples, log_dir, t_kill, cfg = fly_until_avoid(flight_models, tmp_path, signal.SIGTERM)
    # landed and disarmed by the signal: its own exit status (mavrl_deploy/outcome.py), not an arrival's 0
    assert rc == EXIT_SIGNAL and "ended in done" in out, out
    assert "outcome landed by signal: SIGTERM" in out, out
    assert ap.crash is None and not ap.armed and ap.state.pos_enu_m[2] < 0.05
    landed = [t for t, armed, p, v, m, f in samples if not armed and p[2] < 0.05]
    assert landed, samples[-1]
    report("sigterm_landed", landed[0] - t_sig)
    (log,) = list(log_dir.glob("*.mcap"))
    with FlightLogReader(log) as reader:
        s = reader.summary()
        codes = [e["code"] for e in reader.events()]
    assert s.complete and "abort_requested" in codes and codes[-1] == "landed", codes
