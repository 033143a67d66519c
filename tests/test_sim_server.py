"""The sim camera stream (wire format, socket server/client), the lockstep simulator and `mavrl sim` as a process."""

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mavrl_deploy.config import load_sim_config  # noqa: E402
from mavrl_deploy.records import D435I_848X480, CameraIntrinsics, DepthFrame  # noqa: E402
from sim_bridge.camera_stream import (  # noqa: E402
    HEADER_LEN,
    CameraServer,
    CameraStreamError,
    SimCameraClient,
    decode_header,
    encode_frame,
    parse_address,
)
from sim_bridge.px4.modes import MODE_TAKEOFF  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent


def small_world():
    from sim_bridge.world.model import World

    # A tree 4 m ahead (east) of the start and a box to the left; open sky above.
    return World(cylinders_m=[[4.0, 0.0, 0.4, 5.0]], boxes_m=[[5.0, 3.0, 1.0, 0.5, 0.5, 1.0, 0.3]],
                 ellipsoids_m=np.zeros((0, 6)), bounds_xy_m=(-10.0, 10.0, -10.0, 10.0), height_limit_m=10.0,
                 start_enu_m=(0.0, 0.0, 0.0), goal_enu_m=(8.0, 0.0, 2.0))


def frame(seq: int, w: int = 64, h: int = 48, value: int = 1234) -> DepthFrame:
    depth = np.full((h, w), value, dtype=np.uint16)
    depth[0, :] = 0
    return DepthFrame(depth, stamp_s=seq / 30.0, seq=seq, intrinsics=CameraIntrinsics(w, h, 40.0, 41.0, 32.0, 24.0))


def test_wire_format_round_trip_and_errors():
    f = frame(7)
    header, payload = encode_frame(f, sent_monotonic_s=12.5)
    assert len(header) == HEADER_LEN == 64 and header[:4] == b"MVD1" and len(payload) == 64 * 48 * 2
    seq, stamp, sent, intr, n = decode_header(header)
    assert (seq, stamp, sent, n) == (7, 7 / 30.0, 12.5, 64 * 48 * 2)
    assert intr == CameraIntrinsics(64, 48, 40.0, 41.0, 32.0, 24.0)
    assert np.array_equal(np.frombuffer(bytes(payload), "<u2").reshape(48, 64), f.depth_mm)
    with pytest.raises(CameraStreamError, match="magic"):
        decode_header(b"XXXX" + header[4:])
    with pytest.raises(CameraStreamError, match="payload"):
        decode_header(header[:52] + (5).to_bytes(4, "little") + header[56:])
    with pytest.raises(CameraStreamError, match="uint16"):
        encode_frame(DepthFrame(np.zeros((48, 64), np.float32), 0.0, 0, f.intrinsics))
    with pytest.raises(CameraStreamError, match="expected 'unix"):
        parse_address("udp:127.0.0.1:5")
    assert parse_address("tcp:127.0.0.1:14600")[1] == ("127.0.0.1", 14600)


@pytest.mark.parametrize("kind", ["unix", "tcp"])
def test_server_and_client_newest_frame_gaps_and_reconnect(tmp_path, kind):
    address = f"unix:{tmp_path / 'cam.sock'}" if kind == "unix" else "tcp:127.0.0.1:0"
    server = CameraServer(address)
    client = SimCameraClient(server.address, reconnect_s=0.05)
    assert client.latest() is None
    deadline = time.monotonic() + 5.0
    while server.n_clients == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    for seq in (0, 1, 5):  # frames 2-4 never sent: the client sees the gap
        server.publish(frame(seq, value=100 + seq))
        got = client.wait_for(seq, timeout_s=5.0)
        assert got is not None and got.seq == seq and got.depth_mm[5, 5] == 100 + seq and got.depth_mm[0, 0] == 0
        assert got.stamp_s == seq / 30.0 and got.intrinsics.fy_px == 41.0
    assert client.stats.frames == 3 and client.stats.dropped == 3
    assert client.latest() is client.latest()  # non-blocking, same object until a newer frame arrives
    age = time.monotonic() - client.latest_sent_monotonic_s
    assert 0.0 <= age < 60.0
    # The server goes away and comes back at the same address: the client reconnects by itself.
    address2 = server.address
    server.close()
    server = CameraServer(address2)
    deadline = time.monotonic() + 5.0
    while server.n_clients == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    server.publish(frame(9))
    assert client.wait_for(9, timeout_s=5.0) is not None and client.stats.connects == 2
    client.close()
    server.close()
    if kind == "unix":
        assert not (tmp_path / "cam.sock").exists()


def test_a_live_unix_socket_is_not_stolen(tmp_path):
    address = f"unix:{tmp_path / 'cam.sock'}"
    with CameraServer(address), pytest.raises(OSError, match="in use"):
        CameraServer(address)


def test_lockstep_camera_frames_at_30_hz_match_a_direct_render(tmp_path):
    from sim_bridge.camera.depth_camera import DepthCamera
    from sim_bridge.lockstep import LockstepSim

    cfg = load_sim_config()
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, depth_noise="off"))
    world = small_world()
    address = f"unix:{tmp_path / 'cam.sock'}"
    with LockstepSim(cfg, world, camera_address=address) as sim:
        client = SimCameraClient(address, reconnect_s=0.05)
        deadline = time.monotonic() + 5.0
        while sim.camera_server.n_clients == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sim.autopilot.set_mode(MODE_TAKEOFF) == 0 and sim.autopilot.arm() == 0
        sim.step(4.0)  # climb to MIS_TAKEOFF_ALT = 2.5 m
        assert sim.frames_rendered == 121 and sim.latest_frame.seq == 120  # frames 0..120 at k/30 s over [0, 4] s
        seqs = []
        for _ in range(50):  # 1 s in 20 ms steps
            sim.step(0.02)
            seqs.append(sim.latest_frame.seq)
        assert seqs == sorted(seqs) and set(seqs) == set(range(120, 151))  # at most one new frame per step, none skipped
        got = client.wait_for(150, timeout_s=10.0)
        assert got is not None and got.seq == 150 and abs(got.stamp_s - 5.0) <= 0.002
        assert got.intrinsics == D435I_848X480 and got.depth_mm.shape == (480, 848) and got.depth_mm.dtype == np.uint16
        assert abs(sim.state.pos_enu_m[2] - 2.5) < 0.2
        reference = DepthCamera.from_config(world, cfg.camera, "off").render_body(
            sim.state.pos_enu_m, sim.state.q_enu_flu, cfg.camera.position_body_m, cfg.camera.rpy_body_deg)
        assert np.array_equal(got.depth_mm, reference)
        # Hovering at 2.5 m looking east: the trunk's front (x = 3.6) is ~3.5 m from the camera (mounted 0.1 m
        # forward), and the open sky in the top corners is 0 (no data).
        assert got.depth_mm[240, 424] == pytest.approx(3500 - 1000 * sim.state.pos_enu_m[0], abs=20)
        assert (got.depth_mm[:50, :50] == 0).all() and (got.depth_mm[:50, -50:] == 0).all()
        client.close()


def test_lockstep_is_deterministic_for_a_seed():
    from sim_bridge.lockstep import LockstepSim

    cfg = load_sim_config()

    def fly(seed):
        with LockstepSim(cfg, None, camera=False, seed=seed) as sim:
            ap = sim.autopilot
            assert ap.set_mode(MODE_TAKEOFF) == 0 and ap.arm() == 0  # the same checks as the MAVLink commands
            sim.step(4.0)
            return sim.state.pos_enu_m.copy()

    a, b, c = fly(1), fly(1), fly(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a[2] == pytest.approx(2.5, abs=0.3)


def test_world_argument(tmp_path):
    from sim_bridge.server import load_world_arg

    path = tmp_path / "w.json"
    small_world().save(path)
    assert load_world_arg(str(path)) == small_world()
    with pytest.raises(ValueError, match="neither an integer seed nor an existing world JSON"):
        load_world_arg(str(tmp_path / "missing.json"))


def test_mavrl_sim_help_documents_ports_and_options():
    out = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "sim", "--help"], capture_output=True, text=True,
                         cwd=REPO_ROOT, timeout=60)
    assert out.returncode == 0
    for needle in ("14580", "14540", "udpin:127.0.0.1:14540", "--world", "--speed", "--config", "--camera",
                   "--no-camera", "--listen", "--send-to", "SIGTERM", "unix:/tmp/mavrl-sim-camera.sock"):
        assert needle in out.stdout, needle


def _start_sim(args, tmp_path):
    path = tmp_path / "w.json"
    small_world().save(path)
    return subprocess.Popen([sys.executable, "-m", "mavrl_deploy.cli", "sim", "--world", str(path), *args],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _read_until(proc, prefix: str, timeout_s: float = 120.0) -> list[str]:
    lines = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith(prefix):
            return lines
    raise AssertionError(f"no line starting {prefix!r} from mavrl sim; got {lines}")


@pytest.mark.integration
@pytest.mark.parametrize("sig, camera", [(signal.SIGTERM, True), (signal.SIGINT, False)])
def test_mavrl_sim_runs_serves_and_stops_cleanly(tmp_path, sig, camera):
    link = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190, dialect="common")
    port = link.port.getsockname()[1]
    sock = tmp_path / "cam.sock"
    args = ["--listen", "127.0.0.1:0", "--send-to", f"127.0.0.1:{port}"]
    args += ["--camera", f"unix:{sock}"] if camera else ["--no-camera"]
    proc = _start_sim(args, tmp_path)
    try:
        lines = _read_until(proc, "vehicle:")
        assert any(f"sending to 127.0.0.1:{port}" in line for line in lines)
        assert any(line.startswith("camera:  " + (f"unix:{sock}" if camera else "off")) for line in lines)
        hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        assert hb is not None and hb.autopilot == 12 and hb.type == 2
        link.mav.command_long_send(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)  # POSCTL
        ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=30)
        assert ack is not None and ack.command == 176 and ack.result == 0
        if camera:
            with SimCameraClient(f"unix:{sock}") as client:
                frame_ = client.wait_for(0, timeout_s=60.0)
                assert frame_ is not None and frame_.depth_mm.shape == (480, 848)
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        assert "stopped at sim time" in out
        if camera:
            assert not sock.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        link.close()
