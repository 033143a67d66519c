"""MAVLink 2 signing end to end over real UDP sockets: the daemon's MavlinkLink and the sim autopilot with one key.

Both sides sign what they send and drop (and count) what is unsigned, signed with another key, or replayed;
the key never shows in a repr, a log record or an error message; a key file others can read is refused.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mavrl_deploy.clock import ManualClock, MonotonicClock  # noqa: E402
from mavrl_deploy.config import load_sim_config  # noqa: E402
from mavrl_deploy.dryrun import free_udp_port as _free_udp_port  # below the ephemeral range
from mavrl_deploy.mavlink.errors import HeartbeatTimeout, SigningKeyError  # noqa: E402
from mavrl_deploy.mavlink.link import MavlinkLink  # noqa: E402
from mavrl_deploy.mavlink.wire import mavlink  # noqa: E402
from mavrl_deploy.records import RateThrustCommand  # noqa: E402
from sim_bridge.px4.autopilot import SimAutopilot  # noqa: E402
from sim_bridge.px4.modes import MODE_LOITER, MODE_POSCTL, px4_custom_mode  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(101, 133))
OTHER_KEY = bytes(range(1, 33))
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()




def _key_file(tmp_path: Path, key: bytes = KEY, mode: int = 0o600, name: str = "mavlink.key") -> Path:
    p = tmp_path / name
    p.write_bytes(key)
    os.chmod(p, mode)
    return p


def _secret_forms(key: bytes) -> list[str]:
    """Every way the key could leak into text."""
    return [key.hex(), key.hex().upper(), repr(key), key.decode("latin-1"), str(list(key))]


def _assert_no_key(text: str, key: bytes = KEY) -> None:
    for form in _secret_forms(key):
        assert form not in text, "the signing key leaked"


class Client:
    """A raw pymavlink endpoint (a GCS or an intruder) that talks to the autopilot at `addr`."""

    def __init__(self, addr, key: bytes | None = None, sysid: int = 255, compid: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:{addr[0]}:{addr[1]}", source_system=sysid,
                                               source_component=compid, dialect="common")
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.acks: list[tuple[int, int]] = []
        self.heard = 0

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def drain(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_type() == "BAD_DATA":
                continue
            self.heard += 1
            if m.get_type() == "COMMAND_ACK":
                self.acks.append((m.command, m.result))

    def close(self) -> None:
        self.conn.close()


def _lockstep(ap: SimAutopilot, seconds: float, *clients: Client, link: MavlinkLink | None = None) -> None:
    for _ in range(int(round(seconds / 0.01))):
        ap.step(0.01)
        for c in clients:
            c.drain()
        if link is not None:
            link.poll()


# --- both sides with the same key ------------------------------------------------------------------


@pytest.mark.integration
def test_signed_daemon_link_arms_and_flies_offboard_on_the_signed_sim_autopilot(cfg, tmp_path, caplog):
    """The real pair (MavlinkLink + SimAutopilot, real-time thread) with one key: heartbeat, OFFBOARD,
    arming and a climb on rate setpoints all work, and nothing of either side's was rejected."""
    caplog.set_level(logging.DEBUG)
    ours = _free_udp_port()
    ap = SimAutopilot(cfg, listen=("127.0.0.1", 0), send_to=("127.0.0.1", ours), signing_key=KEY)
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", command_timeout_s=0.3,
                               signing_key_file=str(_key_file(tmp_path))), MonotonicClock())
    ap.start()
    try:
        assert link.signing and ap.signing
        assert link.wait_heartbeat(5.0).autopilot == "px4" and link.mode.name == "AUTO.LOITER"

        def stream(thrust: float = 0.0) -> None:
            link.poll()
            link.send_rate_thrust(RateThrustCommand(np.zeros(3), thrust))

        link.set_companion_mode(on_wait=stream)
        t_end = time.monotonic() + 1.2              # PX4 arms in OFFBOARD only with a setpoint stream
        while time.monotonic() < t_end:
            stream()
            time.sleep(0.02)
        link.arm(on_wait=stream)
        z0 = link.telemetry.pos_enu_m[2]
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            stream(0.65)
            time.sleep(0.01)
        tm = link.telemetry
        assert tm.armed and tm.mode.name == "OFFBOARD" and ap.armed
        assert tm.pos_enu_m[2] - z0 > 0.5, "the signed setpoints are obeyed: thrust above hover climbs"
        assert link.stats.signature_rejected == 0 and link.stats.bad_data == 0
        assert ap.signature_rejected == 0 and ap.bad_data == 0
    finally:
        ap.close()
        link.close()
    text = repr(link) + repr(ap) + caplog.text + str(link.stats.as_dict())
    assert "signing=True" in repr(link) and "signing=True" in repr(ap)
    _assert_no_key(text)


# --- the autopilot's side -------------------------------------------------------------------------------


def test_signed_sim_autopilot_drops_unsigned_and_wrongly_signed_commands_and_counts_them(cfg):
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=None, signing_key=KEY)
    unsigned, wrong, good = Client(ap.listen_addr), Client(ap.listen_addr, OTHER_KEY), Client(ap.listen_addr, KEY)
    try:
        unsigned.command(SET_MODE, 1, *MODE_POSCTL)
        unsigned.conn.mav.set_mode_send(1, 1, px4_custom_mode(*MODE_POSCTL))
        unsigned.command(ARM, 1)
        # A frame with an id the dialect lacks is returned by pymavlink before any CRC or signature check:
        # it must not count as a message that passed (and earn its sender the telemetry).
        frame = bytearray(unsigned.conn.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(unsigned.conn.mav))
        frame[7:10] = (60001).to_bytes(3, "little")
        unsigned.conn.write(bytes(frame))
        _lockstep(ap, 0.1, unsigned)
        assert ap.signature_rejected == 3 and ap.bad_data == 1 and not ap.armed and ap.mode == MODE_LOITER
        assert unsigned.acks == [] and unsigned.heard == 0, "an unauthenticated sender gets no answer, no telemetry"
        wrong.command(SET_MODE, 1, *MODE_POSCTL)
        wrong.command(ARM, 1)
        _lockstep(ap, 0.1, wrong)
        assert ap.signature_rejected == 5 and not ap.armed and ap.mode == MODE_LOITER
        assert wrong.acks == [] and wrong.heard == 0
        good.command(SET_MODE, 1, *MODE_POSCTL)
        _lockstep(ap, 0.1, good)
        assert good.acks == [(SET_MODE, mavlink.MAV_RESULT_ACCEPTED)] and ap.mode == MODE_POSCTL
        assert good.heard > 10, "a sender that passed the check gets telemetry"
        assert ap.signature_rejected == 5 and ap.bad_data == 1
    finally:
        for c in (unsigned, wrong, good):
            c.close()
        ap.close()


def test_replayed_and_forged_timestamp_packets_do_not_lock_out_the_genuine_sender(cfg):
    """A captured signed command played back is dropped (its timestamp is not newer); a forged packet that
    claims the genuine stream with a far-future timestamp but a wrong signature must not advance that
    stream's timestamp (pymavlink's stock check would, and every genuine packet after it would be dropped)."""
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=None, signing_key=KEY)
    good = Client(ap.listen_addr, KEY, sysid=255, compid=190)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        captured = good.conn.mav.command_long_encode(1, 1, SET_MODE, 0, 1, *MODE_POSCTL, 0, 0, 0, 0).pack(good.conn.mav)
        good.conn.write(captured)
        _lockstep(ap, 0.05, good)
        assert good.acks == [(SET_MODE, 0)] and ap.mode == MODE_POSCTL
        ap.set_mode(MODE_LOITER)
        good.conn.write(captured)                                   # replay
        _lockstep(ap, 0.05, good)
        assert ap.mode == MODE_LOITER and len(good.acks) == 1 and ap.signature_rejected == 1
        # The forgery: the genuine stream's link id / system / component, timestamp 2^48 - 1, junk signature.
        forged = bytearray(good.conn.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(good.conn.mav))
        forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")
        forged[-6:] = bytes(6)
        raw.sendto(bytes(forged), ap.listen_addr)
        _lockstep(ap, 0.05, good)
        assert ap.signature_rejected == 2 and not ap.armed
        good.command(SET_MODE, 1, *MODE_POSCTL)                      # the genuine sender still gets through
        _lockstep(ap, 0.05, good)
        assert good.acks[-1] == (SET_MODE, 0) and ap.mode == MODE_POSCTL
    finally:
        raw.close()
        good.close()
        ap.close()


def test_sim_autopilot_signs_everything_it_sends(cfg):
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=None, signing_key=KEY)
    client = Client(ap.listen_addr, KEY)
    checker = mavutil.mavlink.MAVLink(None)
    checker.signing.secret_key = KEY          # verify each datagram with the key, independently of the client
    checker.robust_parsing = True
    try:
        client.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        ap.step(0.01)
        ap.statustext(mavlink.MAV_SEVERITY_INFO, "hello from the signed sim")
        ap.step(0.5)
        kinds, signed = set(), []
        client.conn.port.setblocking(False)
        while True:
            try:
                data = client.conn.port.recv(65535)
            except BlockingIOError:
                break
            for m in checker.parse_buffer(data) or []:
                signed.append(m.get_type() != "BAD_DATA" and bool(m.get_header().incompat_flags & 1))
                kinds.add(m.get_type())
        assert len(signed) > 50 and all(signed), "every message carries a valid signature for the key"
        assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "STATUSTEXT"} <= kinds
    finally:
        client.close()
        ap.close()


# --- the daemon's side --------------------------------------------------------------------------------------


@pytest.mark.parametrize("sim_key", [None, OTHER_KEY], ids=["unsigned", "wrong-key"])
def test_signed_link_rejects_telemetry_from_an_unsigned_or_wrongly_keyed_sim(cfg, tmp_path, sim_key):
    ours = _free_udp_port()
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", ours),
                      signing_key=sim_key)
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", signing_key_file=str(_key_file(tmp_path))),
                       MonotonicClock())
    try:
        _lockstep(ap, 1.5, link=link)
        assert link.telemetry is None, "no heartbeat or telemetry accepted"
        assert link.stats.signature_rejected > 100 and link.stats.autopilot_messages == 0
        with pytest.raises(HeartbeatTimeout, match="rejected by signing") as err:
            link.wait_heartbeat(timeout_s=0.2)
        _assert_no_key(str(err.value))
        # ... and what the link sends is signed with its key, so an autopilot with another key drops it.
        link.send_command(SET_MODE, (1.0, *MODE_POSCTL))
        time.sleep(0.05)
        ap.poll()
        if sim_key is not None:
            assert ap.signature_rejected > 0 and ap.mode == MODE_LOITER
        else:
            assert ap.mode == MODE_POSCTL, "an autopilot without signing reads signed messages (MAVLink 2)"
    finally:
        ap.close()
        link.close()


def test_spoofed_autopilot_with_the_right_ids_is_rejected_when_signing_is_on(cfg, tmp_path):
    """Without signing, a sender using the autopilot's own system/component ids is indistinguishable from
    it; with signing, its unsigned telemetry is dropped while the genuine autopilot's is used."""
    ours = _free_udp_port()
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", ours), signing_key=KEY)
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", signing_key_file=str(_key_file(tmp_path))),
                       MonotonicClock())
    spoof = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ours}", source_system=1, source_component=1, dialect="common")
    try:
        _lockstep(ap, 0.5, link=link)
        assert link.telemetry is not None and not link.telemetry.armed
        rejected = link.stats.signature_rejected
        for _ in range(50):
            spoof.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, px4_custom_mode(6), 4)
            spoof.mav.local_position_ned_send(0, 40.0, 40.0, -40.0, 0.0, 0.0, 0.0)
            _lockstep(ap, 0.01, link=link)
        tm = link.telemetry
        assert link.stats.signature_rejected - rejected == 100
        assert not tm.armed and tm.mode.name == "AUTO.LOITER" and np.allclose(tm.pos_enu_m, 0.0, atol=0.05)
    finally:
        spoof.close()
        ap.close()
        link.close()


# --- the key itself -----------------------------------------------------------------------------------------


def test_key_file_readable_by_others_is_refused_by_the_link_and_by_mavrl_sim(cfg, tmp_path, capsys):
    from mavrl_deploy.cli import main

    loose = _key_file(tmp_path, mode=0o644)
    with pytest.raises(SigningKeyError, match=r"mode 0644; expected 0600") as err:
        MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{_free_udp_port()}", signing_key_file=str(loose)),
                    MonotonicClock())
    _assert_no_key(str(err.value))
    assert main(["sim", "--world", "0", "--no-camera", "--signing-key", str(loose)]) == 2
    captured = capsys.readouterr()
    assert "--signing-key" in captured.err and "mode 0644; expected 0600" in captured.err and str(loose) in captured.err
    _assert_no_key(captured.out + captured.err)


def test_bad_key_errors_never_show_the_key(cfg):
    short = KEY[:31]
    with pytest.raises(ValueError, match="must be 32 bytes") as err:
        SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=None, signing_key=short)
    _assert_no_key(str(err.value), short)
    with pytest.raises(ValueError, match="must be 32 bytes") as err:
        SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=None, signing_key=KEY.hex())
    _assert_no_key(str(err.value))


@pytest.mark.integration
def test_mavrl_sim_with_signing_key_answers_signed_commands_only(tmp_path):
    """`mavrl sim --signing-key FILE` as its own process: the first line says signing is on (not the key),
    an unsigned command gets nothing, a signed one gets a (signed) COMMAND_ACK."""
    from sim_bridge.world.model import World

    world = tmp_path / "w.json"
    World(cylinders_m=[[4.0, 0.0, 0.4, 5.0]], boxes_m=np.zeros((0, 7)), ellipsoids_m=np.zeros((0, 6)),
          bounds_xy_m=(-10.0, 10.0, -10.0, 10.0), height_limit_m=10.0, start_enu_m=(0.0, 0.0, 0.0),
          goal_enu_m=(8.0, 0.0, 2.0)).save(world)
    listen = _free_udp_port()
    key_file = _key_file(tmp_path, key=KEY.hex().encode() + b"\n")
    proc = subprocess.Popen([sys.executable, "-m", "mavrl_deploy.cli", "sim", "--world", str(world), "--no-camera",
                             "--listen", f"127.0.0.1:{listen}", "--send-to", "127.0.0.1:9", "--signing-key",
                             str(key_file), "--duration", "20"],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    unsigned, signed = Client(("127.0.0.1", listen)), Client(("127.0.0.1", listen), KEY)
    try:
        first = proc.stdout.readline()
        if "MAVLink 2 signing on" not in first:
            proc.kill()
            raise AssertionError(f"mavrl sim did not start with signing: {first}{proc.communicate(timeout=10)[0]}")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not signed.acks:
            unsigned.command(SET_MODE, 1, *MODE_POSCTL)
            signed.command(SET_MODE, 1, *MODE_POSCTL)
            time.sleep(0.1)
            unsigned.drain()
            signed.drain()
        assert signed.acks and signed.acks[0] == (SET_MODE, mavlink.MAV_RESULT_ACCEPTED)
        assert unsigned.acks == []
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        _assert_no_key(first + out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        unsigned.close()
        signed.close()


def test_one_forged_timestamp_packet_does_not_lock_the_daemon_link_out_of_its_autopilot(cfg, tmp_path):
    """pymavlink's stock check records a packet's timestamp before its HMAC: a single packet with the
    autopilot's ids, a huge timestamp and a junk signature would make every genuine packet look like a
    replay. The link's strict check (mavrl_deploy/mavlink/signing.py) must keep accepting the autopilot."""
    port = _free_udp_port()
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", port), signing_key=KEY)
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{port}", signing_key_file=str(_key_file(tmp_path))),
                       MonotonicClock())
    forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(50):
            ap.step(0.01)
            link.poll()
        assert link.stats.autopilot_messages > 0 and link.stats.signature_rejected == 0
        m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        m.signing.secret_key = bytes(32)
        m.signing.sign_outgoing = True
        buf = bytearray(m.heartbeat_encode(2, 12, 0, 0, 3).pack(m))
        buf[-12:-6] = (2**48 - 1).to_bytes(6, "little")     # the largest timestamp there is
        forger.sendto(bytes(buf), ("127.0.0.1", port))
        time.sleep(0.05)
        before = link.stats.autopilot_messages
        for _ in range(100):
            ap.step(0.01)
            link.poll()
        assert link.stats.signature_rejected >= 1, "the forged packet must be rejected"
        assert link.stats.autopilot_messages - before > 50, "the genuine autopilot must still be heard"
    finally:
        forger.close()
        link.close()
        ap.close()
