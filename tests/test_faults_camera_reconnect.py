"""The camera goes away and comes back in flight: the sim camera's socket server is closed and restarted.

The lockstep sim publishes its frames through a real `CameraServer` on a Unix socket and the flight loop reads
them with the daemon's own `SimCameraSource` (the `mavrl sim` camera client), as `mavrl fly --camera` does. One
second into the avoid phase the server is closed (the client sees the connection drop: a camera unplugged, the
sim's camera process restarting) and a new one is started on the same address 1.5 s later. The supervisor brakes
on stale depth, the client reconnects by itself, fresh frames arrive, and the mission resumes and arrives: no
restart of the daemon.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, report, small_config

from mavrl_deploy.records import Phase

pytestmark = pytest.mark.integration
OUTAGE_S = 1.5


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


def test_camera_server_restart_brakes_then_fresh_depth_resumes_without_a_restart(flight_models, empty_world, tmp_path):
    from mavrl_deploy.sensors.sim import SimCameraSource
    from sim_bridge.camera_stream import CameraServer

    cfg = small_config()
    with tempfile.TemporaryDirectory(prefix="mavrl-cam-") as sock_dir:    # AF_UNIX paths are <= 107 bytes
        address = f"unix:{Path(sock_dir) / 'camera.sock'}"
        holder: dict = {}

        def setup(sim):
            sim.camera_server = CameraServer(address)

        def factory(sim):
            # Lockstep: the sim clock is the flight clock, so the boot offset is zero.
            holder["src"] = SimCameraSource(address, lambda: 0.0)
            return holder["src"]

        def inject(loop, sim, relay, t):
            if "t0" not in holder:
                holder["t0"] = t
                holder["frames_before"] = loop.stats.depth_frames
                sim.camera_server.close()
                sim.camera_server = None
            elif sim.camera_server is None and t >= holder["t0"] + OUTAGE_S and "t_back" not in holder:
                holder["t_back"] = t
                sim.camera_server = CameraServer(address)

        f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=8.0, sim_setup=setup,
                        depth_factory=factory)
    r = f.result
    codes = r.event_codes()
    i = codes.index("depth_stale")
    stale = r.events[i]
    assert stale.to_phase == Phase.BRAKE
    assert stale.t_s - holder["t0"] <= cfg.safety.depth_stale_s + 0.1
    assert codes.index("recovered") > i and "goal_reached" in codes and r.phase == Phase.DONE, codes
    # Recovered only after the server came back, on frames from the new connection.
    assert r.events[codes.index("recovered")].t_s > holder["t_back"]
    assert holder["src"].stats.connects >= 2
    assert f.loop.stats.depth_frames > holder["frames_before"] + 30
    assert_safe_end(f, "landed")
    report("camera_reconnect_brake", f.watch.to_hover_s())
