"""What the flight loop needs of its collaborators: one typing.Protocol per port, with its rate and failure contract.

The loop owns one thread and ticks at flight.setpoint_rate_hz (100 Hz); each port is called from that thread
only, except where a contract says otherwise. A port never raises into the tick for bad data from outside
(a failsafe reacts instead); an exception it does raise is a bug, which `run()` counts and survives (and, ticks
failing in a row, brakes on the autopilot's position control, then asks for its land mode: loop.py). The real implementations:
`mavlink.link.MavlinkLink`, `policy.OnnxPolicy` (and `benchmark.reactive.ReactivePolicy`), `mpc.AccelMpc`,
`flightlog.FlightLogWriter`, `systemd_notify.SystemdNotifier`; the clocks of `clock.py` and `dryrun.LockstepClock`;
the depth sources of `sensors/`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from mavrl_deploy.records import (
    DepthFrame,
    PolicyAction,
    RateThrustCommand,
    StateEstimate,
    SupervisorEvent,
    Telemetry,
)


class Clock(Protocol):
    """The flight clock (s). A MonotonicClock makes the loop real time; any other is virtual (lockstep)."""

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class PendingCommand(Protocol):
    """A COMMAND_LONG in flight; the link's poll() resends it and resolves it from COMMAND_ACK (or a timeout)."""

    result: int | None          # MAV_RESULT once answered

    @property
    def done(self) -> bool: ...

    @property
    def accepted(self) -> bool: ...

    def error(self) -> Exception | None: ...


class Dialect(Protocol):
    """How one autopilot family names its modes (mavlink.dialects.Px4Dialect, ArduPilotDialect)."""

    name: str                   # "px4", "ardupilot"
    companion_mode: str         # the mode that follows our setpoints: OFFBOARD, GUIDED
    land_mode: str
    follows_position_targets: bool   # False: brakes and holds go out as a level attitude, zero climb rate
    takeoff: str                # "position" (targets), "nav_takeoff" (MAV_CMD_NAV_TAKEOFF), "climb_rate"
    climb_rate_field: bool      # SET_ATTITUDE_TARGET.thrust carries a climb rate (ArduPilot's default)

    def mode_params(self, mode_name: str) -> tuple[float, ...]: ...

    def thrust_field(self, thrust_norm: float, climb_rate_m_s: float | None) -> float: ...

    def lean_limit_deg(self, angle_max_cd: float | None) -> float: ...


class LinkStats(Protocol):
    def as_dict(self) -> dict: ...


class Link(Protocol):
    """The autopilot over MAVLink.

    Rate: poll() every tick (>= 50 Hz), also between ticks when fileno() is readable; setpoints every tick
    while commanding (PX4 needs >= 2 Hz: COM_OF_LOSS_T). Failure: poll() never blocks and never raises
    (malformed, foreign or unsigned messages are counted in `stats`); the send_* calls never raise and never
    transmit a non-finite number (False: not sent); `telemetry` None until the first heartbeat."""

    @property
    def telemetry(self) -> Telemetry | None: ...

    @property
    def dialect(self) -> Dialect: ...

    @property
    def stats(self) -> LinkStats: ...

    def fileno(self) -> int | None: ...

    def poll(self, max_messages: int = ...) -> list[Telemetry]: ...

    def request_telemetry_streams(self, kinematic_hz: float = ...) -> list[Any]: ...

    def send_command(self, command: int, params: tuple[float, ...] = (), label: str = "") -> PendingCommand: ...

    def param(self, name: str) -> float | None: ...      # an autopilot parameter read on connect (None: not yet)

    def send_rate_thrust(self, cmd: RateThrustCommand, climb_rate_m_s: float | None = None) -> bool: ...

    def send_attitude_thrust(self, q_enu_flu: np.ndarray, thrust_norm: float,
                             climb_rate_m_s: float | None = None) -> bool: ...

    def send_position_target(self, pos_enu_m=None, vel_enu_m_s=None, accel_enu_m_s2=None,
                             yaw_enu_rad: float | None = None) -> bool: ...

    # The ground station's side (start = "pilot"): the autopilot's mission and home, commands addressed to us,
    # STATUSTEXT to the operator. read_mission blocks (calling on_wait) and raises MissionError; the rest never raise.
    @property
    def home_global(self) -> Any: ...

    @property
    def mission_current(self) -> tuple[int, int] | None: ...

    def read_mission(self, on_wait: Any = None) -> list[Any]: ...

    def take_commands(self) -> list[Any]: ...

    def ack_command(self, msg: Any, result: int) -> bool: ...

    def send_statustext(self, severity: int, text: str) -> bool: ...

    def close(self) -> None: ...


class DepthSource(Protocol):
    """A camera. Rate: its own (30 Hz); the depth worker polls it. Failure: latest() never blocks; one that raises
    is a camera that stopped (frames stop getting newer: stale depth)."""

    def latest(self) -> DepthFrame | None: ...

    def close(self) -> None: ...


class PolicyStepResult(Protocol):
    action: PolicyAction
    action_raw: np.ndarray
    z_t: np.ndarray


class Policy(Protocol):
    """The network. Rate: step() / step_encoded() every flight.policy_period_s (0.1 s); frame_encoder on every
    frame as it arrives (the depth worker's thread); prime() between ticks, shortly before a step.
    Failure: policy.NonFiniteOutputError / PolicyInputError from a step (the supervisor brakes:
    nonfinite_policy); prime() never raises for a model it could load. build_stack refuses a model whose
    manifest does not fit the config (model_fit.py)."""

    model_dir: Any                                # where it was loaded from (for messages)
    manifest: Any                                 # manifest.ModelManifest, or None: nothing to check against the config

    @property
    def depth_spec(self) -> Any: ...              # depth.DepthPreprocessSpec: how frames become its input

    @property
    def has_decoder(self) -> bool: ...

    @property
    def frame_encoder(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """The encoder to run on each frame as it arrives (then step_encoded on its code), or None: step()."""
        ...

    def reset(self) -> None: ...

    def step(self, depth_u8: np.ndarray, x_t: np.ndarray) -> PolicyStepResult: ...

    def step_encoded(self, z_vae: np.ndarray, x_t: np.ndarray) -> PolicyStepResult: ...

    def prime(self) -> bool: ...                   # warm the step's caches; False: nothing to warm

    def reconstruct(self, z_t: np.ndarray) -> Any: ...    # policy.Reconstruction (has_decoder only)


class MpcCommand(Protocol):
    rates_frd_rad_s: np.ndarray
    thrust_norm: float


class MpcResult(Protocol):
    command: MpcCommand
    used_fallback: bool
    reason: str                # why the fallback flew: "deadline" (the loop's load), a solver failure, ...


class Mpc(Protocol):
    """Acceleration + yaw rate -> body rates + thrust. Rate: solve() every avoid-phase tick (100 Hz).
    Failure: never raises; a failed or late solve flies its geometric fallback (used_fallback, reason)."""

    def solve(self, state: Any, action: PolicyAction, now_s: float) -> MpcResult: ...   # state: mpc.MpcState

    def reset(self) -> None: ...


class LogStats(Protocol):
    dropped: int


class FlightLog(Protocol):
    """The MCAP flight log. Rate: every call returns at once (records are encoded and written by its own thread,
    which yields to the loop's tick gate). Failure: no call raises; a full queue drops (counted in stats()),
    a stopped writer (disk full, I/O error) sets `failure` and the flight goes on."""

    @property
    def failure(self) -> str | None: ...

    def yield_to(self, gate: Any) -> None: ...

    def stats(self) -> LogStats: ...

    def log_depth(self, frame: DepthFrame) -> bool: ...

    def log_network_input(self, stamp_s: float, image_u8: np.ndarray) -> bool: ...

    def log_reconstruction(self, stamp_s: float, images_u8: Callable[[], np.ndarray]) -> bool: ...

    def log_telemetry(self, tm: Telemetry) -> bool: ...

    def log_state(self, state: StateEstimate) -> bool: ...

    def log_observation(self, stamp_s: float, x_t: np.ndarray) -> bool: ...

    def log_action(self, stamp_s: float, action: PolicyAction, raw: np.ndarray | None = None) -> bool: ...

    def log_mpc_result(self, stamp_s: float, result: MpcResult) -> bool: ...

    def log_setpoint(self, cmd: RateThrustCommand, sent: bool = True, thrust_field: float | None = None,
                     q_enu_flu=None) -> bool: ...

    def log_position_setpoint(self, stamp_s: float, pos_enu_m=None, vel_enu_m_s=None, yaw_enu_rad: float | None = None,
                              sent: bool = True) -> bool: ...

    def log_event(self, event: SupervisorEvent) -> bool: ...

    def log_text(self, stamp_s: float, message: str, level: int = ..., name: str = ...) -> bool: ...

    def log_loop_timing(self, stamp_s: float, tick_ms: float, overrun_ms: float = 0.0, overruns: int = 0,
                        **extra_ms: float) -> bool: ...

    def log_link_stats(self, stamp_s: float, stats: dict) -> bool: ...

    def close(self) -> Any: ...


class Notifier(Protocol):
    """The service manager (systemd sd_notify). Rate: READY once, WATCHDOG every watchdog_interval_s (or
    DEFAULT_WATCHDOG_S), STATUS every few seconds and on each phase change, from inside the tick, so a stalled
    loop stops feeding the watchdog. Failure: never raises; `enabled` False makes every call a no-op."""

    @property
    def enabled(self) -> bool: ...

    @property
    def watchdog_interval_s(self) -> float | None: ...

    def ready(self, status: str = "") -> bool: ...

    def watchdog(self) -> bool: ...

    def status(self, text: str) -> bool: ...

    def stopping(self) -> bool: ...
