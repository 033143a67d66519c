"""`mavrl fly` with `[flight] start = "pilot"` against `mavrl sim`, both as their own processes over real UDP, for 30 s
with no pilot: a recording relay between them parses every datagram the daemon sends, and no COMMAND_LONG /
COMMAND_INT arm, mode change, take-off or land (nor a SET_MODE) ever leaves the daemon."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from conftest import REPO_ROOT
from pymavlink.dialects.v20 import common as mav

pytestmark = [pytest.mark.integration, pytest.mark.slow]
FORBIDDEN = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND)


class WireRecorder:
    """One UDP socket between the sim and the daemon: the sim's datagrams go to the daemon, the daemon's to the sim,
    each of the daemon's parsed and recorded (message type, command)."""

    def __init__(self, daemon_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.daemon = ("127.0.0.1", daemon_port)
        self.sim: tuple[str, int] | None = None
        self.sent: list[tuple[str, int | None]] = []
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            if addr == self.daemon:
                for msg in self.parser.parse_buffer(data) or []:
                    kind = msg.get_type()
                    self.sent.append((kind, getattr(msg, "command", None)))
                if self.sim is not None:
                    self.sock.sendto(data, self.sim)
            else:
                self.sim = addr
                self.sock.sendto(data, self.daemon)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        self.sock.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_fly_with_start_pilot_and_no_pilot_sends_no_arm_or_mode_change_for_30_s(tmp_path):
    daemon_port = _free_port()
    relay = WireRecorder(daemon_port)
    camera = f"unix:{tmp_path / 'cam.sock'}"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    cli = [sys.executable, "-m", "mavrl_deploy.cli"]
    sim = subprocess.Popen([*cli, "sim", "--world", "3", "--listen", "127.0.0.1:0", "--send-to",
                            f"127.0.0.1:{relay.port}", "--camera", camera, "--no-gcs"], cwd=REPO_ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    fly = None
    try:
        assert sim.stdout.readline().startswith("MAVLink:")
        fly = subprocess.Popen([*cli, "fly", "--config", "calibration/sim.toml", "--start", "pilot", "--mavlink",
                                f"udpin:127.0.0.1:{daemon_port}", "--camera", camera, "--log-dir", str(tmp_path)],
                               cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 240.0
        while not any(kind == "SET_POSITION_TARGET_LOCAL_NED" for kind, _ in relay.sent):   # in stand-by
            assert fly.poll() is None and time.monotonic() < deadline, fly.stdout.read() if fly.poll() is not None else ""
            time.sleep(0.2)
        time.sleep(30.0)
        assert fly.poll() is None, "the daemon exited while waiting for the pilot"
        fly.send_signal(signal.SIGTERM)
        out, _ = fly.communicate(timeout=60)
    finally:
        for proc in (fly, sim):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=30)
        relay.close()
    assert fly.returncode == 0, out[-3000:]
    assert "start = pilot" in out and "standby" in out
    commands = [(kind, cmd) for kind, cmd in relay.sent if kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE")]
    assert not [c for c in commands if c[0] == "SET_MODE" or c[1] in FORBIDDEN], commands
    kinds = {kind for kind, _ in relay.sent}
    assert "HEARTBEAT" in kinds and "SET_POSITION_TARGET_LOCAL_NED" in kinds       # it was alive and streaming
    assert not kinds & {"SET_ATTITUDE_TARGET"}                                      # stand-by holds, nothing flies
