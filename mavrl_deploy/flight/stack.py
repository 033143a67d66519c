"""The one place a FlightLoop is put together: `build_stack` wires the config, the ports (link, depth source,
policy, MPC, flight log, clock, notifier) and the loop's own parts (supervisor, estimator, depth worker, guards,
pilot, actuator) into a FlightLoop. `mavrl fly`, both dry runs, `mavrl bench --mode full` and the tests all
build theirs here; only the ports they pass differ."""

from __future__ import annotations

import numpy as np

from mavrl_deploy.clock import MonotonicClock
from mavrl_deploy.config import DroneConfig
from mavrl_deploy.depth import camera_pose
from mavrl_deploy.estimator import Estimator
from mavrl_deploy.flight.actuate import Actuator
from mavrl_deploy.flight.guards import DepthGuard, ProximityWatch, StarvationMonitor
from mavrl_deploy.flight.loop import FlightLoop, LoopParts
from mavrl_deploy.flight.pilot import Pilot
from mavrl_deploy.flight.ports import Clock, DepthSource, FlightLog, Link, Mpc, Notifier, Policy
from mavrl_deploy.flight.realtime import TickGate
from mavrl_deploy.flight.service import ServiceHeartbeat
from mavrl_deploy.flight.stats import LoopCounters
from mavrl_deploy.model_fit import check_model_fits_config
from mavrl_deploy.safety import Supervisor
from mavrl_deploy.sensors.worker import AttitudeHistory, DepthWorker


def build_stack(cfg: DroneConfig, *, link: Link, depth_source: DepthSource, policy: Policy, mpc: Mpc, log: FlightLog,
                clock: Clock, goal_enu_m, notifier: Notifier | None = None, auto_start: bool = True,
                depth_thread: bool | None = None) -> FlightLoop:
    """A FlightLoop flying to goal_enu_m (E, N, U m in the autopilot's local frame) on these ports; with
    `[flight] start = "pilot"` goal_enu_m may be None (the goals come from the autopilot's mission).

    The loop is real time when the clock is a MonotonicClock (its thread prioritised, telemetry taken in between
    ticks from the link's descriptor), virtual otherwise (lockstep). depth_thread: preprocess depth in a worker
    thread (default: when real time) or, False, in the loop's thread just before each tick (deterministic lockstep
    flights; still outside the tick's timing). auto_start: arm as soon as the preflight passes."""
    if goal_enu_m is None and cfg.flight.start != "pilot":
        raise ValueError("build_stack: no goal_enu_m; only [flight] start = \"pilot\" takes its goals from the "
                         "ground station's mission")
    goal = np.full(3, np.nan) if goal_enu_m is None else np.asarray(goal_enu_m, dtype=float).reshape(-1)
    if goal_enu_m is not None and (goal.shape != (3,) or not np.all(np.isfinite(goal))):
        raise ValueError(f"build_stack: goal_enu_m = {goal_enu_m!r}; expected three finite numbers (E, N, U) in metres")
    if policy.manifest is not None:     # the model flown must be the one trained for this config (model_fit.py)
        check_model_fits_config(policy.manifest, cfg, str(policy.model_dir))
    real_time = isinstance(clock, MonotonicClock)
    period_s = 1.0 / cfg.flight.setpoint_rate_hz
    gate = TickGate()        # the log writer and the depth worker do their work between ticks (tick_gate.py)
    log.yield_to(gate)
    # gravity_align: the worker re-levels each frame with the attitude at its exposure, from the telemetry
    attitudes = AttitudeHistory() if cfg.policy.gravity_align else None
    depth = DepthWorker(depth_source, policy.depth_spec, threaded=real_time if depth_thread is None else bool(depth_thread),
                        gate=gate, clock=clock, camera_rotation=None if attitudes is None else _camera_rotation(cfg, attitudes),
                        encode=policy.frame_encoder)
    counters = LoopCounters()
    estimator = Estimator(cfg.estimator)
    depth_guard = DepthGuard(cfg)
    proximity = ProximityWatch(cfg)
    pilot = Pilot(cfg, link, policy, mpc, log, estimator, depth, depth_guard, counters, period_s, proximity)
    return FlightLoop(LoopParts(
        cfg=cfg, link=link, depth=depth, policy=policy, log=log, clock=clock, real_time=real_time, goal_enu_m=goal,
        supervisor=Supervisor(cfg.safety, cfg.flight, None if goal_enu_m is None else goal, start_t_s=clock.now(),
                              auto_start=auto_start),
        estimator=estimator, counters=counters, gate=gate, depth_guard=depth_guard, pilot=pilot,
        actuator=Actuator(cfg, link, log, pilot, counters), starvation=StarvationMonitor(cfg.flight),
        heartbeat=ServiceHeartbeat(notifier), attitudes=attitudes, proximity=proximity))


def _camera_rotation(cfg: DroneConfig, attitudes: AttitudeHistory):
    """q_enu_cam of the camera's optical frame at t_s from the telemetry attitudes (on the depth worker's thread)."""
    cam = cfg.camera

    def rotation(t_s: float, wait: bool):
        q_body = attitudes.at(t_s, wait)
        if q_body is None:
            return None
        return camera_pose(np.zeros(3), q_body, cam.position_body_m, cam.rpy_body_deg)[1]

    return rotation
