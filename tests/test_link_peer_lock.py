"""The daemon's `udpin` link locks to the autopilot's address (mavlink/peer_lock.py) over real loopback UDP.

Before, pymavlink's udpin kept one client per source address forever and sent every setpoint to all of them:
junk senders received our setpoints and each write got slower with every one of them. Now the link sends only to
the sender of the first valid autopilot heartbeat from the target system (signed, where signing is on), and
every message from another address is dropped before the telemetry and counted."""

from __future__ import annotations

import os
import socket
from dataclasses import replace

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from mavrl_deploy.clock import ManualClock, MonotonicClock  # noqa: E402
from mavrl_deploy.config import load_sim_config  # noqa: E402
from mavrl_deploy.dryrun import free_udp_port  # noqa: E402
from mavrl_deploy.mavlink.link import MavlinkLink  # noqa: E402
from mavrl_deploy.mavlink.peer_lock import RELOCK_SILENCE_S, PeerLock  # noqa: E402
from mavrl_deploy.mavlink.wire import mavlink  # noqa: E402
from mavrl_deploy.records import RateThrustCommand  # noqa: E402
from sim_bridge.px4.autopilot import SimAutopilot  # noqa: E402
from sim_bridge.px4.modes import px4_custom_mode  # noqa: E402

JUNK_SENDERS = 300
KEY = bytes(range(40, 72))


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


def _junk_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _received(s: socket.socket) -> int:
    n = 0
    while True:
        try:
            s.recv(65535)
        except BlockingIOError:
            return n
        n += 1


def _pump(ap, link, seconds: float, dt: float = 0.01) -> None:
    for _ in range(int(round(seconds / dt))):
        ap.step(dt)
        link.poll()


def _impostor_messages(rng: np.random.Generator) -> list[bytes]:
    """What a junk sender sends: the autopilot's own ids (a fake position, an autopilot heartbeat), another system's
    heartbeat, and garbage."""
    fake = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    return [fake.heartbeat_encode(2, 12, 129, px4_custom_mode(6), 4, 3).pack(fake),
            fake.local_position_ned_encode(10, 50.0, 50.0, -50.0, 9.0, 9.0, 9.0).pack(fake),
            other.heartbeat_encode(2, 12, 129, 0, 4, 3).pack(other),
            rng.integers(0, 256, 64, dtype=np.uint8).tobytes()]


@pytest.mark.integration
def test_udpin_link_locks_to_the_autopilot_and_sends_to_nobody_else(cfg):
    ours = free_udp_port()
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}"), MonotonicClock())
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", ours))
    junk = [_junk_socket() for _ in range(JUNK_SENDERS)]
    rng = np.random.default_rng(5)
    try:
        # Before the autopilot speaks: a GCS heartbeat and a fake position from the autopilot's ids take no lock.
        gcs = mavlink.MAVLink(None, srcSystem=1, srcComponent=190)
        junk[0].sendto(gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3).pack(gcs),
                       ("127.0.0.1", ours))
        junk[1].sendto(_impostor_messages(rng)[1], ("127.0.0.1", ours))
        link.poll()
        assert link.telemetry is None and link.stats.peer_locks == 0
        _pump(ap, link, 0.5)
        assert link.telemetry is not None and link.stats.peer_locks == 1
        assert sum(_received(s) for s in junk) <= 1      # before the lock only our heartbeat went to the last sender
        for i, s in enumerate(junk):
            for d in _impostor_messages(rng):
                s.sendto(d, ("127.0.0.1", ours))
            if i % 10 == 9:                  # the loop keeps polling (a socket buffer holds a few hundred)
                _pump(ap, link, 0.01)
        for _ in range(100):
            link.send_rate_thrust(RateThrustCommand(np.zeros(3), 0.5))
            _pump(ap, link, 0.01)
        assert sum(_received(s) for s in junk) == 0, "a junk sender received our messages"
        st = link.stats
        assert st.foreign_address >= 4 * JUNK_SENDERS and st.peer_locks == 1
        assert st.foreign_system >= JUNK_SENDERS and st.bad_data > 0     # still counted by kind
        assert ap._setpoint is not None and ap._setpoint.kind == "rates", "the autopilot got the setpoints"
        np.testing.assert_allclose(link.telemetry.pos_enu_m, ap.state.pos_enu_m, atol=0.05)
        assert link.telemetry.mode.name == "AUTO.LOITER" and not link.telemetry.armed
        link.set_mode("POSCTL", on_wait=lambda: ap.step(0.01))    # commands still reach it, acks still come back
    finally:
        for s in junk:
            s.close()
        ap.close()
        link.close()


@pytest.mark.integration
def test_with_signing_an_unsigned_impostor_heartbeat_takes_no_lock(cfg, tmp_path):
    key_file = tmp_path / "k.bin"
    key_file.write_bytes(KEY)
    os.chmod(key_file, 0o600)
    ours = free_udp_port()
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", signing_key_file=str(key_file)),
                       MonotonicClock())
    impostor = _junk_socket()
    ap = None
    try:
        for _ in range(20):
            impostor.sendto(_impostor_messages(np.random.default_rng(1))[0], ("127.0.0.1", ours))
        link.poll()
        assert link.stats.peer_locks == 0 and link.telemetry is None and link.stats.signature_rejected >= 20
        ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", ours),
                          signing_key=KEY)
        _pump(ap, link, 0.5)
        assert link.stats.peer_locks == 1 and link.telemetry is not None
        _received(impostor)
        for _ in range(50):
            link.send_rate_thrust(RateThrustCommand(np.zeros(3), 0.5))
            _pump(ap, link, 0.01)
        assert _received(impostor) == 0 and ap._setpoint is not None
    finally:
        impostor.close()
        if ap is not None:
            ap.close()
        link.close()


def test_peer_lock_takes_the_first_autopilot_heartbeat_and_moves_only_after_a_silence():
    m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = m.heartbeat_encode(2, 12, 129, 0, 4, 3)
    gcs_hb = m.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    pos = m.local_position_ned_encode(10, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    for msg in (hb, gcs_hb, pos):
        msg.pack(m)
    other = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    other_hb = other.heartbeat_encode(2, 12, 129, 0, 4, 3)
    other_hb.pack(other)
    a, b = ("127.0.0.1", 14580), ("127.0.0.1", 50000)
    lock = PeerLock(target_system=1)
    assert not lock.accepts(pos, b, 0.0) and not lock.accepts(gcs_hb, b, 0.0) and not lock.accepts(other_hb, b, 0.0)
    assert lock.address is None
    assert lock.accepts(hb, a, 0.1) and lock.address == a and lock.locks == 1
    assert lock.accepts(pos, a, 0.2)
    assert not lock.accepts(hb, b, 0.3) and not lock.accepts(pos, b, 0.3) and lock.address == a
    assert not lock.accepts(hb, b, 0.2 + RELOCK_SILENCE_S - 0.01)
    assert lock.accepts(hb, b, 0.2 + RELOCK_SILENCE_S) and lock.address == b and lock.locks == 2
    assert not lock.accepts(pos, a, 0.3 + RELOCK_SILENCE_S)
