"""Hostile input: thousands of malformed and random datagrams and well-formed messages from unexpected system
ids over real loopback UDP, thrown at the daemon's MAVLink port (MavlinkLink) and at the sim autopilot; and
truncated, corrupted and empty MCAP flight logs given to every reader (FlightLogReader's typed readers,
`mavrl log info`, `mavrl log export`, `mavrl calibrate hover-thrust`).

Neither MAVLink side raises, both count what they dropped, and both keep serving the genuine peer afterwards
(as PX4 does: docs/px4.md, "Random bytes and a command from an unexpected system id do not disturb it").
Every flood has a fixed size (a few thousand datagrams, seeded) and runs the sim in lockstep, so it is
bounded in count and in time. Damaged logs give a clear error or the complete part, never anything else.
(tests/test_flightlog.py already counts the messages of cut and corrupted files and covers `log info` on an
empty and a cut file; here: what the typed readers recover, item by item, and the export tool.)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mavrl_deploy.clock import ManualClock, MonotonicClock  # noqa: E402
from mavrl_deploy.config import LoggingConfig, load_sim_config  # noqa: E402
from mavrl_deploy.dryrun import free_udp_port as _free_udp_port  # below the ephemeral range
from mavrl_deploy.estimator import StateEstimate  # noqa: E402
from mavrl_deploy.flightlog.format import FlightLogError  # noqa: E402
from mavrl_deploy.flightlog.reader import FlightLogReader  # noqa: E402
from mavrl_deploy.flightlog.writer import FlightLogWriter  # noqa: E402
from mavrl_deploy.mavlink.link import MavlinkLink  # noqa: E402
from mavrl_deploy.mavlink.modes import LandedState, decode_mode  # noqa: E402
from mavrl_deploy.mavlink.telemetry import Telemetry  # noqa: E402
from mavrl_deploy.mavlink.wire import mavlink  # noqa: E402
from mavrl_deploy.records import CameraIntrinsics, DepthFrame, Phase, RateThrustCommand, SupervisorEvent  # noqa: E402  # noqa: E402
from sim_bridge.px4.autopilot import SimAutopilot  # noqa: E402
from sim_bridge.px4.modes import MODE_LOITER, MODE_OFFBOARD, MODE_POSCTL, px4_custom_mode  # noqa: E402

KEY = bytes(range(7, 39))
FLOOD_DATAGRAMS = 3000
MIN_PART = 50                    # calibrate.MIN_SAMPLES: what a fit needs
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()




def _hostile_datagrams(rng: random.Random, n: int, valid_frames: list[bytes]) -> list[bytes]:
    """n datagrams of the kinds a radio link, a fuzzer or a confused peer produces. `valid_frames` are
    well-formed frames that claim the target's trusted peer; they only appear damaged (bad CRC,
    truncated, inflated length, unknown flags), so none of them may be accepted."""
    out = []
    kinds = ("random", "v2_magic", "v1_magic", "bad_crc", "truncated", "long_len", "bad_flags", "unknown_id",
             "zeros", "repeated_magic")
    for i in range(n):
        kind = kinds[i % len(kinds)]
        frame = bytearray(rng.choice(valid_frames))
        if kind == "random":
            d = rng.randbytes(rng.randint(1, 300))
        elif kind == "v2_magic":
            d = b"\xfd" + rng.randbytes(rng.randint(0, 280))
        elif kind == "v1_magic":
            d = b"\xfe" + rng.randbytes(rng.randint(0, 270))
        elif kind == "bad_crc":
            frame[-1 - rng.randint(0, 1)] ^= 1 << rng.randint(0, 7)
            d = bytes(frame)
        elif kind == "truncated":
            d = bytes(frame[:rng.randint(1, len(frame) - 1)])
        elif kind == "long_len":
            frame[1] = min(255, frame[1] + rng.randint(1, 200))     # the length byte promises more than follows
            d = bytes(frame)
        elif kind == "bad_flags":
            frame[2] |= 0x80 | rng.randint(2, 0x7F) & ~1            # incompat flags we cannot know
            d = bytes(frame)
        elif kind == "unknown_id":
            frame[7:10] = rng.randint(60000, 0xFFFFFF).to_bytes(3, "little")
            d = bytes(frame)
        elif kind == "zeros":
            d = bytes(rng.randint(1, 512))
        else:
            d = b"\xfd" * rng.randint(1, 400)
        out.append(d)
    return out


def _pump(ap: SimAutopilot, link: MavlinkLink | None, seconds: float, dt: float = 0.01) -> list:
    snapshots = []
    for _ in range(int(round(seconds / dt))):
        ap.step(dt)
        if link is not None:
            snapshots.extend(link.poll())
    return snapshots


def _pair(cfg, tmp_path: Path | None = None, key: bytes | None = None):
    ours = _free_udp_port()
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", ours), signing_key=key)
    mcfg = replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", command_timeout_s=0.3)
    if key is not None:
        p = tmp_path / "k.bin"
        p.write_bytes(key)
        os.chmod(p, 0o600)
        mcfg = replace(mcfg, signing_key_file=str(p))
    link = MavlinkLink(mcfg, MonotonicClock())
    _pump(ap, link, 0.5)
    assert link.telemetry is not None and link.telemetry.pos_valid
    return ap, link, ours


# --- the daemon's MAVLink port -------------------------------------------------------------------------


@pytest.mark.integration
def test_daemon_link_survives_a_flood_of_malformed_datagrams_and_still_decodes_the_autopilot(cfg):
    ap, link, port = _pair(cfg)
    fake = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the autopilot's own ids, at 50 m away
    valid = [fake.local_position_ned_encode(10, 50.0, 50.0, -50.0, 9.0, 9.0, 9.0).pack(fake),
             fake.heartbeat_encode(2, 12, 129, px4_custom_mode(6), 4, 3).pack(fake),
             fake.attitude_quaternion_encode(10, 0.0, 1.0, 0.0, 0.0, 3.0, 3.0, 3.0, [0.0] * 4).pack(fake),
             fake.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR).pack(fake)]
    flood = _hostile_datagrams(random.Random(2024), FLOOD_DATAGRAMS, valid)
    flood += [random.Random(9).randbytes(8000) for _ in range(3)]  # a few jumbo datagrams
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    heartbeats0 = link.stats.heartbeats
    try:
        for i, d in enumerate(flood):
            raw.sendto(d, ("127.0.0.1", port))
            if i % 50 == 49:            # the flight loop keeps ticking through the flood
                _pump(ap, link, 0.01)
        _pump(ap, link, 0.05)
        st = link.stats
        assert st.bad_data >= 0.5 * FLOOD_DATAGRAMS and st.bad_bytes > 100_000
        assert st.unknown_message > 0
        truth = ap.state
        tm = link.telemetry
        np.testing.assert_allclose(tm.pos_enu_m, truth.pos_enu_m, atol=0.05)
        assert not tm.armed and tm.mode.name == "AUTO.LOITER" and tm.landed_state.name == "ON_GROUND"
        assert abs(tm.q_enu_flu[0]) > 0.99, "the damaged attitude frames (a 180 deg roll) were not taken"
        # Telemetry still flows and is decoded after the flood, and commands still reach the autopilot.
        after = _pump(ap, link, 1.2)
        assert len(after) > 50 and link.stats.heartbeats > heartbeats0
        link.set_mode("POSCTL", on_wait=lambda: ap.step(0.01))
        assert ap.mode == MODE_POSCTL
    finally:
        raw.close()
        ap.close()
        link.close()


@pytest.mark.integration
def test_messages_from_an_unexpected_system_id_never_change_the_links_telemetry(cfg):
    ap, link, port = _pair(cfg)
    _pump(ap, link, 2.1)                         # HOME_POSITION (0.5 Hz) and SYS_STATUS have arrived
    ap.set_mode(MODE_OFFBOARD)                   # arming is now refused: no setpoint stream yet
    _pump(ap, link, 1.1)                         # the next 1 Hz heartbeat shows the mode
    before = link.telemetry
    assert before.home_valid and np.isfinite(before.battery_v) and before.mode.name == "OFFBOARD"
    pending = link.send_command(ARM, (1.0,))     # the sim answers only when it is stepped
    intruders = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=s, source_component=1,
                                            dialect="common") for s in (77, 2, 255)]
    try:
        for _ in range(30):
            for x in intruders:
                m = x.mav
                m.command_ack_send(ARM, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 1, 191)   # a forged answer to us
                m.heartbeat_send(2, mavlink.MAV_AUTOPILOT_PX4, 129, px4_custom_mode(6), 4)
                m.local_position_ned_send(0, 50.0, -50.0, -30.0, 5.0, 5.0, 5.0)
                m.attitude_quaternion_send(0, 0.0, 1.0, 0.0, 0.0, 2.0, 2.0, 2.0, [0.0] * 4)
                m.extended_sys_state_send(0, mavlink.MAV_LANDED_STATE_IN_AIR)
                m.sys_status_send(0, 0, 0, 0, 9000, -1, 3, 0, 0, 0, 0, 0, 0)
                m.home_position_send(0, 0, 0, 100.0, 100.0, -10.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
                m.statustext_send(mavlink.MAV_SEVERITY_EMERGENCY, b"Forged: battery failure")
            link.poll()
        time.sleep(0.02)
        link.poll()
        assert not pending.done, "a COMMAND_ACK from another system must not answer our command"
        st = link.stats
        assert st.foreign_system >= 3 * 30 * 8 and {2, 77, 255} <= st.foreign_system_ids
        _pump(ap, link, 0.05)
        assert pending.done and pending.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        tm = link.telemetry
        np.testing.assert_allclose(tm.pos_enu_m, before.pos_enu_m, atol=0.02)
        np.testing.assert_allclose(tm.q_enu_flu, before.q_enu_flu, atol=0.02)
        np.testing.assert_allclose(tm.home_enu_m, before.home_enu_m)
        assert abs(tm.battery_v - before.battery_v) < 0.2 and tm.battery_pct > 50
        assert not tm.armed and tm.mode.name == "OFFBOARD" and tm.landed_state.name == "ON_GROUND"
        assert not any("Forged" in text for _, _, text in link.statustexts)
    finally:
        for x in intruders:
            x.close()
        ap.close()
        link.close()


# --- the sim autopilot --------------------------------------------------------------------------------------


@pytest.mark.integration
@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
def test_sim_autopilot_keeps_serving_through_random_bytes_and_a_foreign_system_command(cfg, tmp_path, signing):
    ap, link, _ = _pair(cfg, tmp_path, KEY if signing else None)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)  # damaged ARM commands: none may arm it
    valid = [gcs.command_long_encode(1, 1, ARM, 0, 1.0, 21196.0, 0, 0, 0, 0, 0).pack(gcs),
             gcs.set_mode_encode(1, 1, px4_custom_mode(*MODE_POSCTL)).pack(gcs)]
    flood = _hostile_datagrams(random.Random(77), FLOOD_DATAGRAMS, valid)
    # Many senders (distinct source ports): the autopilot's peer table stays bounded and keeps the daemon.
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(40)]
    heartbeats0 = link.stats.heartbeats
    try:
        for i, d in enumerate(flood):
            senders[i % len(senders)].sendto(d, ap.listen_addr)
            if i % 50 == 49:
                _pump(ap, link, 0.01)
        _pump(ap, link, 0.05)
        assert ap.bad_data >= 0.5 * FLOOD_DATAGRAMS
        assert not ap.armed and ap.mode == MODE_LOITER, "no damaged command was executed"
        assert len(ap._peers) <= 32
        # A well-formed command from another system id: PX4 answers that system and keeps serving us.
        other = mavutil.mavlink_connection(f"udpout:{ap.listen_addr[0]}:{ap.listen_addr[1]}", source_system=77,
                                           source_component=191, dialect="common")
        try:
            other.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            rejected0 = ap.signature_rejected
            _pump(ap, link, 0.05)
            ack = other.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
            if signing:
                assert ack is None and ap.signature_rejected == rejected0 + 1, "unsigned: dropped and counted"
            else:
                assert ack is not None and (ack.target_system, ack.target_component) == (77, 191)
                assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        finally:
            other.close()
        after = _pump(ap, link, 1.2)
        assert len(after) > 50 and link.stats.heartbeats > heartbeats0, "the daemon is still served"
        link.set_mode("POSCTL", on_wait=lambda: ap.step(0.01))
        assert ap.mode == MODE_POSCTL
        assert link.stats.bad_data == 0 and link.stats.signature_rejected == 0
    finally:
        for s in senders:
            s.close()
        ap.close()
        link.close()


# --- damaged MCAP flight logs -------------------------------------------------------------------------------

_K = CameraIntrinsics(64, 48, 40.0, 41.0, 32.0, 24.0)


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory) -> bytes:
    """Three seconds of a flight at 100 Hz in many small chunks: states, observations, depth, events."""
    path = tmp_path_factory.mktemp("mcap") / "flight.mcap"
    clock = ManualClock(10.0)
    cfg = LoggingConfig(chunk_size_kb=16, depth_rate_hz=30.0)
    w = FlightLogWriter(path, clock, cfg, metadata={"drone": "sim-5inch"}, threaded=False)
    rng = np.random.default_rng(4)
    for i in range(300):
        clock.advance(0.01)
        t = clock.now()
        w.log_state(StateEstimate(t, np.array([0.01 * i, 1.0, 2.5]), np.array([1.0, 0.0, 0.0]), np.zeros(3),
                                  np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.full(3, 0.01), np.full(3, 0.02),
                                  0.01, 0.0, False))
        w.log_observation(t, np.array([1.0, 2.0, 0.1, -0.5, 0.0, 0.2, math.nan if i % 7 == 0 else 0.01 * i]))
        if i % 4 == 0:
            w.log_depth(DepthFrame(rng.integers(0, 9000, (48, 64), dtype=np.uint16), t - 0.03, i // 4, _K))
        if i % 60 == 30:
            w.log_event(SupervisorEvent(t, Phase.AVOID, Phase.BRAKE, "depth_stale", f"no depth frame ({i})"))
    w.close()
    return path.read_bytes()


def _read_all(path: Path) -> tuple[dict, FlightLogReader]:
    r = FlightLogReader(path)
    with r:
        got = {"states": [(s.t_s, tuple(s.pos_enu_m)) for s in r.states()],
               "observations": [(t, tuple(x)) for t, x in r.observations()],
               "depth": [(f.seq, f.stamp_s, hashlib.sha256(f.depth_mm.tobytes()).hexdigest()) for f in r.depth_frames()],
               "events": [e["detail"] if "detail" in e else json.dumps(e, sort_keys=True) for e in r.events()]}
    return got, r


def _same(a, b) -> bool:
    """Items equal, NaN equal to NaN (observations carry NaN for a missing component)."""
    return json.dumps(a) == json.dumps(b)


def _is_subsequence(part: list, whole: list) -> bool:
    it = iter(json.dumps(x) for x in whole)
    return all(json.dumps(x) in it for x in part)


def test_typed_readers_recover_exactly_the_complete_prefix_of_a_truncated_log(flight_log, tmp_path):
    full_path = tmp_path / "full.mcap"
    full_path.write_bytes(flight_log)
    full, r = _read_all(full_path)
    assert r.complete and not r.problems
    assert len(full["states"]) == 300 and len(full["depth"]) == 75 and len(full["events"]) == 5
    for frac in (0.2, 0.5, 0.85):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(flight_log[:int(len(flight_log) * frac)])
        got, r = _read_all(cut)
        assert not r.complete and r.problems and r.problems[-1].kind == "truncated"
        for kind, items in got.items():
            assert _same(items, full[kind][:len(items)]), f"{kind}: what is recovered is the log's own prefix"
        assert 0 < len(got["states"]) < 300 and len(got["states"]) >= 0.6 * frac * 300, "the complete chunks are kept"


def test_typed_readers_skip_a_corrupt_chunk_and_keep_the_rest_in_order(flight_log, tmp_path):
    full_path = tmp_path / "full.mcap"
    full_path.write_bytes(flight_log)
    full, _ = _read_all(full_path)
    data = bytearray(flight_log)
    for where in (0.3, 0.7):                                   # two damaged sectors
        i = int(len(data) * where)
        data[i:i + 256] = bytes(256)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    got, r = _read_all(bad)
    assert any(p.kind == "corrupt" for p in r.problems) and not r.complete
    for kind, items in got.items():
        assert _is_subsequence(items, full[kind]), f"{kind}: only the log's own items, in order"
    assert 0.5 * 300 < len(got["states"]) < 300 and 0.4 * 75 < len(got["depth"]) < 75


def test_mavrl_log_tools_on_truncated_corrupt_and_empty_logs(flight_log, tmp_path, capsys):
    from mavrl_deploy.cli import main

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flight_log[:len(flight_log) // 2])
    recovered = sum(1 for _ in FlightLogReader(cut).messages(["/state"]))
    out_jsonl, npz = tmp_path / "state.jsonl", tmp_path / "depth.npz"
    assert main(["log", "export", str(cut), "--topic", "/state", "--out", str(out_jsonl), "--depth-npz", str(npz)]) == 0
    err = capsys.readouterr().err
    lines = [json.loads(line) for line in out_jsonl.read_text().splitlines()]
    assert len(lines) == recovered > 0 and all(line["topic"] == "/state" for line in lines)
    assert f"{cut}: truncated" in err or ("truncated" in err and str(cut) in err)
    depth = np.load(npz)
    assert 0 < depth["depth_mm"].shape[0] < 75 and depth["depth_mm"].shape[1:] == (48, 64)

    data = bytearray(flight_log)
    data[len(data) // 2:len(data) // 2 + 256] = bytes(256)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    assert main(["log", "info", str(bad)]) == 0
    out = capsys.readouterr().out
    assert "INCOMPLETE" in out and "problem:" in out and "corrupt" in out
    assert main(["log", "info", "--json", str(bad)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert not info["complete"] and info["problems"] and 150 < info["topics"]["/state"] < 300
    assert main(["log", "export", str(bad), "--topic", "/supervisor/event", "--out", str(tmp_path / "ev.jsonl")]) == 0
    assert "corrupt" in capsys.readouterr().err

    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["log", "export", str(empty), "--out", str(tmp_path / "none.jsonl")]) == 1
    assert "empty file (0 bytes)" in capsys.readouterr().err
    assert not (tmp_path / "none.jsonl").exists()


@pytest.mark.parametrize("keep", ["magic", "header"])
def test_a_log_cut_before_its_first_chunk_gives_a_clear_answer(flight_log, tmp_path, keep):
    """Cut right after the magic, or after the header record: a clear error, or an empty incomplete log."""
    n = 8 if keep == "magic" else 8 + 9 + int.from_bytes(flight_log[9:17], "little")
    p = tmp_path / f"{keep}.mcap"
    p.write_bytes(flight_log[:n])
    try:
        got, r = _read_all(p)
    except FlightLogError as exc:
        assert str(p) in str(exc)
        return
    assert all(items == [] for items in got.values())
    assert not r.complete and r.problems and r.problems[-1].kind == "truncated"


def _hover_log(path: Path, seconds: float = 8.0) -> None:
    """A synthetic airborne hover at 50 Hz: rate/thrust setpoints and telemetry whose vertical velocity
    follows the thrust (what `calibrate hover-thrust` reads: /setpoint and /telemetry)."""
    clock = ManualClock(100.0)
    w = FlightLogWriter(path, clock, LoggingConfig(chunk_size_kb=16), threaded=False)
    vz, z = 0.0, 2.0
    for _ in range(int(seconds * 50)):
        clock.advance(0.02)
        t = clock.now()
        u = 0.5 + 0.1 * math.sin(2.0 * math.pi * 0.4 * t)
        acc = 9.81 * (u / 0.5 - 1.0)
        vz += acc * 0.02
        z += vz * 0.02
        w.log_setpoint(RateThrustCommand(np.zeros(3), u, t))
        w.log_telemetry(Telemetry(
            t_s=t, recv_t_s=t, stamp_boot_s=t, pos_t_s=t, att_t_s=t, pos_enu_m=np.array([0.0, 0.0, z]),
            vel_enu_m_s=np.array([0.0, 0.0, vz]), q_enu_flu=np.array([1.0, 0.0, 0.0, 0.0]), rates_flu_rad_s=np.zeros(3),
            armed=True, mode=decode_mode("px4", 6 << 16), landed_state=LandedState.IN_AIR, system_status=4,
            battery_v=15.8, battery_pct=80.0, home_valid=True, home_enu_m=np.zeros(3), autopilot="px4"))
    w.close()


def test_calibrate_reader_recovers_the_complete_part_and_errors_clearly(tmp_path, capsys):
    from mavrl_deploy.calibrate import CalibrationError, hover_samples_from_log
    from mavrl_deploy.cli import main

    full_path = tmp_path / "hover.mcap"
    _hover_log(full_path)
    full = hover_samples_from_log(full_path)
    data = full_path.read_bytes()
    cut = tmp_path / "hover-cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.6)])
    part = hover_samples_from_log(cut)
    assert MIN_PART <= len(part.t_s) < len(full.t_s)
    # Samples recovered are the full log's own (same times, same values), the last one excepted: its central
    # difference needs the sample after it, which the cut removed.
    n = len(part.t_s) - 1
    np.testing.assert_array_equal(part.t_s[:n], full.t_s[:n])
    np.testing.assert_allclose(part.accel_up_m_s2[:n], full.accel_up_m_s2[:n])
    np.testing.assert_allclose(part.thrust_norm[:n], full.thrust_norm[:n])
    assert main(["calibrate", "hover-thrust", "--log", str(cut)]) == 0, capsys.readouterr().err
    capsys.readouterr()
    short = tmp_path / "hover-short.mcap"
    short.write_bytes(data[:int(len(data) * 0.02)])
    with pytest.raises((CalibrationError, FlightLogError), match=str(short)):
        hover_samples_from_log(short)
    empty = tmp_path / "hover-empty.mcap"
    empty.write_bytes(b"")
    assert main(["calibrate", "hover-thrust", "--log", str(empty)]) == 1
    err = capsys.readouterr().err
    assert "mavrl calibrate hover-thrust:" in err and "empty file (0 bytes)" in err and str(empty) in err

