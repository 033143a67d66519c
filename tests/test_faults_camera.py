"""A camera that returns garbage, in flight (lockstep sim over real UDP, real ONNX Runtime, real MCAP log).

The depth source hands the flight loop the sim camera's frames, new ones on time (so depth is never stale),
but with their content replaced, as a broken driver or sensor would deliver them:
- "zeros": every pixel 0 (no data: emitter off, blinded, firmware fault); depth.py reads no data as far, so
  without a check this would look like open space;
- "invalid": every pixel 50 mm, under the camera's depth_min_m (a covered lens);
- "wrong_size": an image twice the size its intrinsics say (a mode switch the driver did not report);
- "nan_float": float32 metres with NaN rows instead of z16 millimetres (a float depth stream).
The supervisor brakes with `depth_invalid` and the frame's problem in the reason (in the MCAP log), resumes
after brake_recover_s of good frames and arrives; garbage that persists lands after brake_timeout_s. On the
ground a non-z16 camera keeps the preflight from passing. (A camera that stalls: tests/test_failsafes.py; one
whose socket server restarts: tests/test_faults_camera_reconnect.py.)
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, report, small_config

from mavrl_deploy.records import DepthFrame, Phase

pytestmark = pytest.mark.integration
GARBAGE_S = 0.8        # each garbage episode
CLEAN_S = 2.6          # good frames between episodes: brake to a stop, then brake_recover_s (1 s) of health
REASON_NEEDLE = {"zeros": "100% no data", "invalid": "0.0% of pixels hold a depth", "wrong_size": "expected (120, 212)",
                 "nan_float": "non-finite pixels"}


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


def garbage(frame: DepthFrame, mode: str) -> DepthFrame:
    d = frame.depth_mm
    if mode == "zeros":
        data = np.zeros_like(d)
    elif mode == "invalid":
        data = np.full_like(d, 50)
    elif mode == "wrong_size":
        data = np.repeat(np.repeat(d, 2, axis=0), 2, axis=1)
    elif mode == "nan_float":
        data = d.astype(np.float32) / 1000.0
        data[::3] = np.nan
    else:
        raise ValueError(mode)
    return dataclasses.replace(frame, depth_mm=data)


class GarbageDepth:
    """The lockstep camera's frames, each new one replaced by garbage of kind `mode` while mode is set."""

    def __init__(self, sim) -> None:
        self.sim = sim
        self.mode: str | None = None
        self._src = None
        self._out = None

    def latest(self):
        f = self.sim.latest_frame
        if f is not self._src:
            self._src = f
            self._out = f if f is None or self.mode is None else garbage(f, self.mode)
        return self._out

    def close(self) -> None:
        """Nothing to release: the lockstep sim owns the camera this wraps."""


def test_each_kind_of_garbage_brakes_with_its_reason_then_recovers_and_arrives(flight_models, empty_world, tmp_path):
    cfg = small_config()
    holder = {}
    plan = list(REASON_NEEDLE)
    episodes: list[dict] = []

    def factory(sim):
        holder["d"] = GarbageDepth(sim)
        return holder["d"]

    def inject(loop, sim, relay, t):
        holder.setdefault("t0", t)
        k, phase_t = divmod(t - holder["t0"], GARBAGE_S + CLEAN_S)
        k = int(k)
        mode = plan[k] if k < len(plan) and phase_t < GARBAGE_S else None
        if mode is not None and (not episodes or episodes[-1]["mode"] != mode):
            episodes.append({"mode": mode, "t0": t, "t_hover": None})
        holder["d"].mode = mode
        st = sim.state
        ep = episodes[-1] if episodes else None
        if ep is not None and ep["t_hover"] is None and np.hypot(*st.vel_enu_m_s[:2]) < cfg.safety.brake_speed_m_s:
            ep["t_hover"] = t

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=12.0, depth_factory=factory,
                    max_sim_s=60.0)
    r = f.result
    assert [e["mode"] for e in episodes] == plan
    brakes = [e for e in r.events if e.code == "depth_invalid"]
    assert len(brakes) == len(plan), [str(e) for e in r.events]
    for ev, ep in zip(brakes, episodes, strict=True):
        assert REASON_NEEDLE[ep["mode"]] in ev.reason, (ep["mode"], ev.reason)
        assert ev.to_phase == Phase.BRAKE and 0.0 <= ev.t_s - ep["t0"] <= 0.1     # the first bad frame (30 Hz)
        report(f"camera_{ep['mode']}", ep["t_hover"] - ep["t0"])
    codes = r.event_codes()
    assert codes.count("recovered") >= len(plan) and "goal_reached" in codes and r.phase == Phase.DONE, codes
    logged = [e for e in f.logged_events() if e["code"] == "depth_invalid"]
    assert [e["reason"] for e in logged] == [e.reason for e in brakes]
    assert f.loop.stats.policy_failures == 0     # garbage never reached the network
    assert_safe_end(f, "landed")


def test_persistent_garbage_lands_after_the_brake_timeout(flight_models, empty_world, tmp_path):
    cfg = small_config(brake_timeout_s=2.0)
    holder = {}

    def factory(sim):
        holder["d"] = GarbageDepth(sim)
        return holder["d"]

    def inject(loop, sim, relay, t):
        holder["d"].mode = "zeros"

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, depth_factory=factory)
    codes = f.codes()
    assert "depth_invalid" in codes and "brake_timeout" in codes and f.result.phase == Phase.DONE, codes
    assert "goal_reached" not in codes and "recovered" not in codes
    assert_safe_end(f, "landed")
    report("camera_zeros_persistent_landed", f.watch.to_landed_s())


def test_a_float_depth_stream_keeps_the_preflight_from_passing(flight_models, empty_world, tmp_path):
    cfg = small_config(preflight_timeout_s=2.0)
    holder = {}

    def factory(sim):
        holder["d"] = GarbageDepth(sim)
        holder["d"].mode = "nan_float"
        return holder["d"]

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, depth_factory=factory, settle_s=0.5)
    codes = f.codes()
    assert f.result.phase == Phase.ABORTED and codes[-1] == "preflight_timeout", codes
    assert "depth_valid: frame" in f.result.events[-1].reason and "float32" in f.result.events[-1].reason
    assert not f.sim.autopilot.armed and f.sim.state.pos_enu_m[2] < 0.05
