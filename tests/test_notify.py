"""systemd notify from the flight loop: READY=1, periodic WATCHDOG=1 and STATUS on $NOTIFY_SOCKET, and a stalled
loop that stops feeding the watchdog (so systemd's WatchdogSec would restart the daemon).

The test owns the AF_UNIX datagram socket NOTIFY_SOCKET points at. Both tests run against the real-time sim
bridge (`sim_bridge.server.SimServer`: autopilot thread + camera child process) over UDP and the camera socket.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from test_flight import build_models, mission_goal, small_config

from mavrl_deploy.config import PACKAGE_ROOT
from mavrl_deploy.mavlink.link import MavlinkLink
from mavrl_deploy.outcome import EXIT_SIGNAL

pytestmark = pytest.mark.integration
WATCHDOG_USEC = 200_000          # WatchdogSec=0.2 s -> the daemon pings every 0.1 s (half, systemd's advice)


class StallingLink(MavlinkLink):
    """The real link; setting stall_s makes its next poll() block that long first, once (a stuck driver call)."""

    stall_s = 0.0

    def poll(self, *args, **kwargs):
        if self.stall_s > 0.0:
            stall, self.stall_s = self.stall_s, 0.0
            time.sleep(stall)
        return super().poll(*args, **kwargs)


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


class NotifyListener:
    """The systemd side: a datagram socket that records (monotonic time, message) for every line received."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            t = time.monotonic()
            for line in data.decode().splitlines():
                self.messages.append((t, line))

    def times(self, prefix: str) -> list[float]:
        return [t for t, m in self.messages if m.startswith(prefix)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


@pytest.fixture
def sim_server(tmp_path):
    from mavrl_deploy.dryrun import free_udp_port
    from sim_bridge.server import SimServer
    from sim_bridge.world.generator import generate_world

    cfg = small_config()
    world = generate_world(1, obstacle_free=True)
    port = free_udp_port()
    server = SimServer(cfg, world, listen=("127.0.0.1", 0), send_to=("127.0.0.1", port),
                       camera_address=f"unix:{tmp_path / 'cam.sock'}")
    server.start()
    try:
        yield server, port, cfg, world
    finally:
        server.close()


def test_loop_feeds_watchdog_and_stops_when_stalled(flight_models, sim_server, tmp_path):
    from mavrl_deploy.clock import MonotonicClock
    from mavrl_deploy.dryrun import load_policy_and_mpc
    from mavrl_deploy.flight.stack import build_stack
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.records import Phase
    from mavrl_deploy.sensors.sim import SimCameraSource, telemetry_boot_offset
    from mavrl_deploy.systemd_notify import SystemdNotifier

    server, port, cfg, world = sim_server
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    notifier = SystemdNotifier({"NOTIFY_SOCKET": listener.path, "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    policy, mpc = load_policy_and_mpc(cfg, flight_models["goal"])
    clock = MonotonicClock()
    link = StallingLink(dataclasses.replace(cfg.mavlink, url=f"udpin:127.0.0.1:{port}"), clock)
    depth = SimCameraSource(server.camera_address, lambda: telemetry_boot_offset(link))
    writer = FlightLogWriter(tmp_path / "notify.mcap", clock, cfg.logging)
    # On the ground, start not requested: the loop ticks in preflight, which is all the watchdog needs.
    loop = build_stack(cfg, link=link, depth_source=depth, policy=policy, mpc=mpc, log=writer, clock=clock,
                       goal_enu_m=mission_goal(world, cfg), notifier=notifier, auto_start=False)
    runner = threading.Thread(target=loop.run, daemon=True)
    stall_s = 1.0
    try:
        runner.start()
        time.sleep(2.0)
        t_stall = time.monotonic()
        link.stall_s = stall_s             # injected: the next poll blocks for 1 s (a stuck driver call)
        time.sleep(stall_s + 1.5)
        loop.request_abort("test over")
        runner.join(timeout=10)
    finally:
        listener.close()
        notifier.close()
    assert not runner.is_alive() and loop.phase == Phase.ABORTED
    msgs = [m for _, m in listener.messages]
    assert msgs[0] == "READY=1"
    assert any(m.startswith("STATUS=preflight") for m in msgs)
    assert msgs[-1] == "STOPPING=1"
    wd = listener.times("WATCHDOG=1")
    gaps = [b - a for a, b in zip(wd, wd[1:], strict=False)]
    before = [g for a, g in zip(wd[:-1], gaps, strict=True) if a < t_stall - 0.3]
    assert len(before) >= 10 and max(before) < 0.35       # fed every ~0.1 s while the loop runs
    # The stall: no ping for (nearly) the whole stall, i.e. longer than WatchdogSec = 0.2 s.
    stalled = [g for a, g in zip(wd[:-1], gaps, strict=True) if t_stall - 0.3 < a < t_stall + stall_s]
    assert stalled and max(stalled) >= stall_s - 0.15
    assert wd[-1] > t_stall + stall_s + 0.5                 # and fed again afterwards
    # Deadline accounting saw it: an overrun of about the stall's size.
    assert loop.stats.overruns >= 1 and loop.stats.overrun_ms_max >= (stall_s - 0.15) * 1e3


@pytest.mark.slow
def test_fly_daemon_notifies_and_lands_on_sigterm(flight_models, sim_server, tmp_path):
    from mavrl_deploy.dryrun import config_to_toml

    server, port, cfg, world = sim_server
    cfg_path = tmp_path / "small.toml"
    cfg_path.write_text(config_to_toml(cfg))
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    goal = mission_goal(world, cfg, 20.0)
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT), NOTIFY_SOCKET=listener.path, WATCHDOG_USEC=str(WATCHDOG_USEC))
    proc = subprocess.Popen([sys.executable, "-m", "mavrl_deploy.cli", "fly", "--config", str(cfg_path),
                             "--mavlink", f"udpin:127.0.0.1:{port}", "--camera", server.camera_address,
                             "--model", str(flight_models["goal"]), "--log-dir", str(tmp_path / "logs"),
                             "--goal", *(f"{g:.3f}" for g in goal)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("STATUS=avoid" in m for _, m in listener.messages):
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.1)
        assert any("STATUS=avoid" in m for _, m in listener.messages), listener.messages
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == EXIT_SIGNAL, out  # landed and disarmed after the SIGTERM (SuccessExitStatus=3)
    assert "ended in done" in out
    msgs = [m for _, m in listener.messages]
    assert "READY=1" in msgs and msgs[-1] == "STOPPING=1"
    assert any(m.startswith("STATUS=land") for m in msgs)
    assert len(listener.times("WATCHDOG=1")) >= 20
    assert any(p.suffix == ".mcap" for p in (tmp_path / "logs").iterdir())
