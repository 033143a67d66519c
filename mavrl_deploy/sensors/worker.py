"""The depth worker: reads a DepthSource in its own thread and preprocesses each new frame into the network input, off the loop.

The flight loop's tick must stay within a few milliseconds (policy tick + MPC + send, p99 <= 5 ms),
and mapping an 848x480 D435i frame onto the 256x256 network view costs 2-5 ms on a small CPU. So the
worker polls the source (a `DepthSource`: `latest()` never blocks) every `poll_s`, and when a new frame
appears runs `depth.preprocess_depth` on it (and, with `encode`, the policy's encoder: see flight/pilot.py) and
publishes a `PreparedDepth` (the frame, its network image and code, or why the frame is unusable). The loop
reads two references, both swapped atomically:
- `latest()`: the newest raw frame seen (the supervisor's depth age, the log's /depth);
- `prepared()`: the newest preprocessed frame, with its own frame and so its own exposure stamp, so the
  policy's x_t is computed at the time of the image it actually sees (at most one frame older than
  `latest()` while the next one is being prepared).
`threaded=False` does the same work in the caller's thread through `sync()` (lockstep flights call it
before each tick: deterministic, and still outside the tick's timing). `preprocess=False` only relays
frames. With `camera_rotation` (policy.gravity_align) each frame is first re-projected into a level
virtual camera (depth.relevel_depth) with the camera's attitude AT EXPOSURE, which the callable returns
for a stamp (None while the telemetry has not reached that time yet: the frame waits, up to
ATTITUDE_WAIT_FRAMES newer frames, then is prepared with the newest attitude known). `AttitudeHistory` is
such a source: the loop adds every telemetry attitude, the worker interpolates between the two around
the stamp.
A source whose `latest()` raises is treated as a camera that stopped: frames stop getting newer, which
the supervisor handles as stale depth; the error is logged once per kind. Every new frame's stamp is checked
(sensors/stamps.py: finite, increasing, clamped to its arrival on `clock`, the flight clock) before anything
else sees it; a refused frame is never published (counted in `stamp_rejects`, its reason in `stamp_problem`).
"""

from __future__ import annotations

import bisect
import collections
import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from mavrl_deploy.frames import quat_normalize
from mavrl_deploy.records import DepthFrame, PreparedDepth
from mavrl_deploy.sensors.stamps import StampCheck
from mavrl_deploy.thread_priority import background_this_thread

log = logging.getLogger(__name__)

# How often the worker asks the source for a new frame: a 30 Hz camera then waits at most this long.
POLL_S = 0.002
# Give the worker thread this long to stop on close().
JOIN_TIMEOUT_S = 2.0
# Preprocessing times kept (a bounded memory over long flights).
MAX_SAMPLES = 100_000
# A frame is prepared in stages (re-level, preprocess, encode), each started only in a slack of the loop long
# enough for it: the slowest of this many recent runs of that stage, and a guess before the first. Whole, a
# frame (~6 ms on this machine's CPU, 9 ms at p90 under load) rarely fits the slack of a 100 Hz loop (~8 ms), so
# a whole-frame wait gave up and ran into the next tick, where its OpenCV work took the loop's core (a 2-4 ms
# wall-time stall in 20% of the avoid-phase ticks); each stage alone fits.
PREP_HISTORY = 10
FIRST_STAGE_GUESS_MS = 2.0
STAGES = ("relevel", "preprocess", "encode")
# Attitude samples kept (50 Hz telemetry: 2 s, far more than a camera's latency).
ATTITUDE_SAMPLES = 100
# A frame whose exposure the telemetry has not reached yet waits this many polls at most (then the newest
# attitude is used: a stalled telemetry stream must not starve the policy of depth; the supervisor handles
# the stale telemetry itself).
ATTITUDE_WAIT_POLLS = 25


class AttitudeHistory:
    """Body attitudes (w, x, y, z, FLU -> ENU) by measurement time; `add` from one thread, `at` from another."""

    def __init__(self, maxlen: int = ATTITUDE_SAMPLES) -> None:
        self._lock = threading.Lock()
        self._t: collections.deque[float] = collections.deque(maxlen=maxlen)
        self._q: collections.deque[np.ndarray] = collections.deque(maxlen=maxlen)

    def add(self, t_s: float, q_enu_flu) -> None:
        """A sample; out-of-order or repeated times are ignored (telemetry snapshots repeat the last attitude)."""
        if not np.isfinite(t_s):
            return
        with self._lock:
            if self._t and t_s <= self._t[-1]:
                return
            self._t.append(float(t_s))
            self._q.append(np.array(q_enu_flu, dtype=float))

    def at(self, t_s: float, wait: bool = True) -> np.ndarray | None:
        """The attitude at t_s: interpolated between the samples around it (normalised lerp, same hemisphere),
        the oldest before the history, and past the newest None if `wait` else the newest."""
        with self._lock:
            ts, qs = list(self._t), list(self._q)
        if not ts:
            return None
        if t_s >= ts[-1]:
            return None if wait and t_s > ts[-1] else qs[-1]
        i = bisect.bisect_right(ts, t_s)
        if i == 0:
            return qs[0]
        t0, t1, q0, q1 = ts[i - 1], ts[i], qs[i - 1], qs[i]
        a = (t_s - t0) / (t1 - t0)
        if float(q0 @ q1) < 0.0:
            q1 = -q1
        return quat_normalize((1.0 - a) * q0 + a * q1)


class DepthWorker:
    """Newest raw and newest preprocessed depth frame from `source` (see the module docstring)."""

    def __init__(self, source, spec, *, threaded: bool = True, preprocess: bool = True, poll_s: float = POLL_S,
                 camera_rotation: Callable[[float, bool], np.ndarray | None] | None = None, gate=None,
                 encode: Callable[[np.ndarray], np.ndarray] | None = None, clock=None) -> None:
        """clock: the flight clock; a frame's arrival is its time when first seen (without one, the source's
        arrival_s where it sets one): stamps are clamped to it (sensors/stamps.py).
        camera_rotation(stamp_s, wait) -> q_enu_cam (optical frame -> ENU) or None: re-level every frame.
        gate: the flight loop's tick_gate.TickGate; the thread prepares a frame only in a slack long enough.
        encode(image_u8) -> z_vae (policy.OnnxPolicy.encode): run on every prepared image, so the loop's policy
        step only steps the memory (step_encoded)."""
        self.source = source
        self.gate = gate
        self.encode = encode
        self.spec = spec
        self.camera_rotation = camera_rotation
        self._pending: DepthFrame | None = None
        self._pending_polls = 0
        self.threaded = threaded
        self.preprocess = preprocess
        self.poll_s = float(poll_s)
        self.frames = 0                 # new frames seen
        self.errors = 0                 # frames that could not be preprocessed
        self.prep_ms: collections.deque = collections.deque(maxlen=MAX_SAMPLES)   # preparation time of each frame
        self._stage_ms = {stage: collections.deque(maxlen=PREP_HISTORY) for stage in STAGES}
        self.clock = clock
        self._stamps = StampCheck()
        self.stamp_rejects = 0          # new frames refused for their stamp (or for not being a DepthFrame)
        self.stamp_problem: str | None = None   # why the newest refused frame was refused
        self._src_frame = None          # the source's newest object (self._raw is its checked copy)
        self._raw: DepthFrame | None = None
        self._prepared: PreparedDepth | None = None
        self._source_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._frame_ms = 0.0
        if preprocess:
            from mavrl_deploy.depth import warm_up

            warm_up()

    def start(self) -> DepthWorker:
        if self.threaded and self._thread is None and not self._closed:
            self._thread = threading.Thread(target=self._run, name="depth-worker", daemon=True)
            self._thread.start()
        return self

    # -- what the loop reads -----------------------------------------------------------------------

    def latest(self) -> DepthFrame | None:
        """The newest raw frame seen so far (the same object until a newer one arrives), or None."""
        return self._raw

    def prepared(self) -> PreparedDepth | None:
        """The newest preprocessed frame, or None before the first (always None with preprocess=False)."""
        return self._prepared

    def sync(self) -> None:
        """Poll the source once and preprocess a new frame now, in the caller's thread (threaded=False)."""
        self._poll_once()

    def close(self) -> None:
        """Stop the thread and close the source; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=JOIN_TIMEOUT_S)
        self.source.close()

    # -- internals ---------------------------------------------------------------------------------

    def _run(self) -> None:
        background_this_thread()        # the flight loop's thread gets the CPU first when both want it
        while not self._stop.is_set():
            if not self._poll_once(threaded=True):
                self._stop.wait(self.poll_s)

    def _stage_slack_s(self, stage: str) -> float:
        """What a stage is expected to take: the slowest of its last few runs (FIRST_STAGE_GUESS_MS before any)."""
        recent = self._stage_ms[stage]
        return (max(recent) if recent else FIRST_STAGE_GUESS_MS) * 1e-3

    def _stage(self, stage: str, gated: bool, fn, *args):
        """fn(*args), started (when gated) in a slack of the loop long enough for it; its time is recorded."""
        if gated:
            self.gate.wait(self._stage_slack_s(stage))
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            ms = (time.perf_counter() - t0) * 1e3
            self._stage_ms[stage].append(ms)
            self._frame_ms += ms

    def _poll_once(self, threaded: bool = False) -> bool:
        """True when a new frame was taken (and prepared); threaded: in the worker's thread (the gate applies)."""
        try:
            got = self.source.latest()
        except Exception as exc:  # a broken driver: the frames stop getting newer (stale depth), the loop goes on
            text = f"{type(exc).__name__}: {exc}"
            if text != self._source_error:
                self._source_error = text
                log.warning("depth worker: the depth source failed: %s", text)
            got = self._src_frame
        frame = None
        if got is not None and got is not self._src_frame:
            self._src_frame = got
            frame = self._checked(got)
        if frame is not None:
            self._raw = frame
            self.frames += 1
            if self.preprocess:
                self._pending, self._pending_polls = frame, 0
        elif self._pending is None:
            return False
        if self._pending is None:
            return True
        q_cam = None
        if self.camera_rotation is not None:
            self._pending_polls += 1
            q_cam = self.camera_rotation(self._pending.stamp_s, self._pending_polls <= ATTITUDE_WAIT_POLLS)
            if q_cam is None:
                return False
        self._prepared = self._prepare(self._pending, q_cam, gated=threaded and self.gate is not None)
        self._pending = None
        return True

    def _checked(self, frame) -> DepthFrame | None:
        """The new frame with its stamp checked and clamped to its arrival (sensors/stamps.py), or None: refused."""
        if not isinstance(frame, DepthFrame):
            verdict_problem = f"the source returned a {type(frame).__name__}, not a DepthFrame"
            arrival, verdict = math.nan, None
        else:
            arrival = self.clock.now() if self.clock is not None else frame.arrival_s
            verdict = self._stamps.check(frame.stamp_s, arrival if math.isfinite(arrival) else None)
            verdict_problem = verdict.problem
        if verdict is None or not verdict.accepted:
            self.stamp_rejects += 1
            seq = getattr(frame, "seq", "?")
            if self.stamp_problem is None:       # once per spell of refused frames, not per frame
                log.warning("depth worker: frame %s refused: %s", seq, verdict_problem)
            self.stamp_problem = f"frame {seq}: {verdict_problem}"
            return None
        self.stamp_problem = None
        if verdict.stamp_s != frame.stamp_s or (math.isfinite(arrival) and arrival != frame.arrival_s):
            frame = replace(frame, stamp_s=verdict.stamp_s, arrival_s=arrival)
        return frame

    def _prepare(self, frame: DepthFrame, q_enu_cam: np.ndarray | None = None, gated: bool = False) -> PreparedDepth:
        from mavrl_deploy.depth import preprocess_depth, relevel_depth

        self._frame_ms = 0.0            # the stages' own time, not the waits between them
        try:
            depth_mm = frame.depth_mm
            if q_enu_cam is not None:
                depth_mm, _ = self._stage("relevel", gated, relevel_depth, depth_mm, frame.intrinsics, q_enu_cam)
            image = self._stage("preprocess", gated, functools.partial(preprocess_depth, spec=self.spec), depth_mm,
                                frame.intrinsics)
            error = None
        except (ValueError, TypeError, AttributeError) as exc:   # wrong size / dtype / not an array: the camera is broken
            image, error = None, str(exc)
            self.errors += 1
        z_vae, encode_error = None, None
        if image is not None and self.encode is not None:
            try:
                z_vae = self._stage("encode", gated, self.encode, image)
            except Exception as exc:   # NaN/Inf (or any error) from the encoder: the loop's policy step brakes on it
                encode_error = exc
        self.prep_ms.append(self._frame_ms)
        return PreparedDepth(frame, image, error, self._frame_ms, z_vae, encode_error)


__all__ = ["AttitudeHistory", "DepthWorker", "PreparedDepth", "POLL_S"]
