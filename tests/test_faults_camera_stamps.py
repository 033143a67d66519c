"""A camera that lies about time or geometry, in flight (lockstep sim over real UDP, real ONNX Runtime, real MCAP log).

- "future": one frame stamped 5 s ahead (or +inf), then the camera stalls: the stamp must not keep the depth
  looking fresh. Before the stamp checks the supervisor aged depth by the stamp alone (`now - stamp` stayed
  negative) and flew blind on the frozen image for 5 s.
- "nan": every frame stamped NaN: before, every tick raised (the estimator's state_at(NaN)), nothing escalated and
  the drone fell out of the sky; now the frames are refused, which is stale depth: brake, then land.
- "tiny" / "nan_intrinsics": 2x2 frames, NaN focal lengths: flown as valid before; now `depth_invalid`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, small_config

from mavrl_deploy.records import CameraIntrinsics, Phase

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


class LyingCamera:
    """The lockstep camera's frames; from `start()` on, rewritten by `mode`:
    future: the first new frame stamped `ahead_s` late, then the camera stalls (the same frame forever);
    nan: every frame stamped NaN; tiny: 2x2 frames with 2x2 intrinsics; nan_intrinsics: NaN focal lengths."""

    def __init__(self, sim, mode: str, ahead_s: float = 5.0) -> None:
        self.sim, self.mode, self.ahead_s = sim, mode, ahead_s
        self.on = False
        self._src = None
        self._out = None
        self.stalled = False

    def latest(self):
        f = self.sim.latest_frame
        if self.stalled or f is self._src:
            return self._out
        self._src = f
        if f is None or not self.on:
            self._out = f
        elif self.mode == "future":
            self._out = dataclasses.replace(f, stamp_s=f.stamp_s + self.ahead_s)
            self.stalled = True
        elif self.mode == "nan":
            self._out = dataclasses.replace(f, stamp_s=math.nan)
        elif self.mode == "tiny":
            self._out = dataclasses.replace(f, depth_mm=np.full((2, 2), 3000, np.uint16),
                                            intrinsics=CameraIntrinsics(2, 2, 1.0, 1.0, 1.0, 1.0))
        elif self.mode == "nan_intrinsics":
            self._out = dataclasses.replace(f, intrinsics=dataclasses.replace(f.intrinsics, fx_px=math.nan,
                                                                              fy_px=math.nan))
        return self._out

    def close(self) -> None:
        """Nothing to release: the lockstep sim owns the camera this wraps."""


def _fly(cfg, models, world, tmp_path, mode, **kw):
    holder = {}

    def factory(sim):
        holder["cam"] = LyingCamera(sim, mode, **kw)
        return holder["cam"]

    def inject(loop, sim, relay, t):
        if not holder["cam"].on:
            holder["cam"].on = True
            holder["t0"] = t

    f = fly_faulted(cfg, world, models["goal"], tmp_path, inject, depth_factory=factory)
    return f, holder["t0"]


@pytest.mark.parametrize("ahead_s", [5.0, math.inf])
def test_a_future_stamp_then_a_stalled_camera_is_stale_depth_at_once(flight_models, empty_world, tmp_path, ahead_s):
    cfg = small_config(brake_timeout_s=2.0)
    f, t0 = _fly(cfg, flight_models, empty_world, tmp_path, "future", ahead_s=ahead_s)
    stale = [e for e in f.result.events if e.code == "depth_stale"]
    assert stale, f.codes()
    # the last honest frame is at most one frame period before t0: stale within depth_stale_s of it
    assert stale[0].t_s - t0 <= cfg.safety.depth_stale_s + 0.1, (stale[0], t0)
    assert f.loop._depth.stamp_rejects >= 1
    assert "brake_timeout" in f.codes() and f.result.phase == Phase.DONE, f.codes()
    assert_safe_end(f, "landed")


def test_nan_stamps_never_reach_the_tick_they_brake_and_land(flight_models, empty_world, tmp_path):
    cfg = small_config(brake_timeout_s=2.0)
    f, t0 = _fly(cfg, flight_models, empty_world, tmp_path, "nan")
    assert f.loop.stats.tick_errors == 0
    codes = f.codes()
    assert "depth_stale" in codes and "brake_timeout" in codes and f.result.phase == Phase.DONE, codes
    assert "not finite" in (f.loop._depth.stamp_problem or "")
    assert_safe_end(f, "landed")


@pytest.mark.parametrize("mode,needle", [("tiny", "is not the configured [camera] 212x120"),
                                         ("nan_intrinsics", "not all finite")])
def test_degenerate_frames_brake_as_depth_invalid_and_land(flight_models, empty_world, tmp_path, mode, needle):
    cfg = small_config(brake_timeout_s=2.0)
    f, t0 = _fly(cfg, flight_models, empty_world, tmp_path, mode)
    invalid = [e for e in f.result.events if e.code == "depth_invalid"]
    assert invalid and needle in invalid[0].reason and invalid[0].t_s - t0 <= 0.1, [str(e) for e in f.result.events]
    codes = f.codes()
    assert "brake_timeout" in codes and f.result.phase == Phase.DONE and "goal_reached" not in codes, codes
    assert f.loop.stats.tick_errors == 0
    assert_safe_end(f, "landed")
