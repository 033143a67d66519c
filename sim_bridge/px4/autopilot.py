"""`SimAutopilot`: a PX4-like MAVLink 2 autopilot over UDP that flies the simulated quadrotor, in real time
or in lockstep. What it does towards a companion computer is described in the package docstring
(sim_bridge/px4/__init__.py); this file wires the parts: UDP in, commands, control, physics, telemetry out.
"""


from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.clock import Clock, ManualClock, MonotonicClock
from mavrl_deploy.config import DroneConfig
from mavrl_deploy.frames import quat_from_yaw_enu, yaw_from_quat_enu_flu
from sim_bridge.px4 import manual, messages, setpoints
from sim_bridge.px4.commander import Px4Commander
from sim_bridge.px4.ids import COMPONENT_ID, CONTROL_RATE_HZ, DEFAULT_LISTEN, DEFAULT_SEND_TO, FORCE_MAGIC, SYSTEM_ID
from sim_bridge.px4.messages import HOME_ALT_AMSL_M, TelemetryView, enu_from_lat_lon
from sim_bridge.px4.mission import MissionServer
from sim_bridge.px4.mode_control import Px4ModeControl
from sim_bridge.px4.modes import (
    LANDED_ON_GROUND,
    MODE_LAND,
    MODE_LOITER,
    MODE_TAKEOFF,
    decode_px4_custom_mode,
)
from sim_bridge.px4.params import MAX_MSG_ID, param_set_value, param_value_message, px4_params, whole_command_param
from sim_bridge.px4.setpoints import Setpoint
from sim_bridge.px4.telemetry import Px4Telemetry
from sim_bridge.px4.transport import Peer, UdpTransport
from sim_bridge.quadrotor import CrashReport, Quadrotor

# MAV_CMD_DO_REPOSITION param2: the only flag PX4 knows; any other bit is UNSUPPORTED.
REPOSITION_CHANGE_MODE = mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
INT32_MAX = 2**31 - 1
# What changes the vehicle's mode or arming: the commands `command_log` records.
MODE_AND_ARM_COMMANDS = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_TAKEOFF,
                         mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_DO_REPOSITION)


class SimAutopilot(Px4Commander, Px4ModeControl, Px4Telemetry):
    """PX4-like autopilot: MAVLink over UDP in front, the simulated quadrotor behind.

    Lockstep: call `step(dt_s)`; everything (UDP input, control, physics, telemetry) happens inside it.
    Real time: `run(stop_event, speed)` (or `start()` / `stop()` for a thread) calls `step` at
    CONTROL_RATE_HZ against `clock`.
    """

    # PX4 sends STATUSTEXT to ground-station links only (ArduPilot: to every active link).
    STATUSTEXT_GCS_ONLY = True

    def __init__(self, config: DroneConfig, world=None, clock: Clock | None = None,
                 listen: tuple[str, int] = DEFAULT_LISTEN, send_to: tuple[str, int] | None = DEFAULT_SEND_TO,
                 start_enu_m=None, start_yaw_enu_rad: float = 0.0, seed: int | None = None,
                 on_crash: Callable[[CrashReport], None] | None = None,
                 on_statustext: Callable[[int, str], None] | None = None,
                 signing_key: bytes | None = None, gcs_listen: tuple[str, int] | None = None,
                 gcs_send_to: tuple[str, int] | None = None) -> None:
        self.config = config
        self.world = world
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.on_crash = on_crash
        self.on_statustext = on_statustext
        # on_message(t_s, link, msg): every message that arrived (parsed, signature passed), before it is handled:
        # what a peer sent, as it reached the autopilot (tests assert on the wire with it).
        self.on_message: Callable[[float, str, object], None] | None = None
        sim = config.sim
        self.quad = Quadrotor(config.airframe, world, seed=sim.seed if seed is None else seed,
                              physics_rate_hz=sim.physics_rate_hz, gust_std_m_s2=sim.gust_std_m_s2)
        self._pdt = self.quad.physics_dt_s
        self._steps_per_tick = max(1, int(round(sim.physics_rate_hz / CONTROL_RATE_HZ)))
        self._specs = self._param_specs(config)
        self.params: dict[str, float] = {k: float(v.default) for k, v in self._specs.items()}
        self._rng = np.random.default_rng(sim.seed if seed is None else seed)
        self._transport = UdpTransport(listen, send_to, signing_key)
        self.listen_addr: tuple[str, int] = self._transport.listen_addr
        self.send_to = self._transport.send_to
        self._peers = self._transport.peers     # address -> Peer, everyone it answers
        # The ground-station link (PX4 SITL: 18570 -> 14550), a second socket with its own peers.
        self._gcs_transport: UdpTransport | None = None
        if gcs_listen is not None:
            try:
                self._gcs_transport = UdpTransport(gcs_listen, gcs_send_to, signing_key, name="gcs")
            except OSError:
                self._transport.close()
                raise
        self.gcs_listen_addr = self._gcs_transport.listen_addr if self._gcs_transport is not None else None
        self.gcs_send_to = self._gcs_transport.send_to if self._gcs_transport is not None else None
        self.forwarded = 0              # messages passed from one link to the other (PX4's MAVLink forwarding)
        self.setpoints_rejected = 0     # offboard setpoints with an infinite or out-of-range field (ignored)
        self.handler_errors = 0         # messages whose handling raised (dropped; the autopilot serves on)
        self.step_errors = 0            # real-time steps that raised (counted; the thread goes on)
        self.last_error = ""
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop_event: threading.Event | None = None
        self.overruns = 0
        self.max_overrun_s = 0.0
        if start_enu_m is None:
            start_enu_m = getattr(world, "start_enu_m", (0.0, 0.0, 0.0)) if world is not None else (0.0, 0.0, 0.0)
        self.reset(start_enu_m, start_yaw_enu_rad)

    def _param_specs(self, config: DroneConfig) -> dict:
        """The parameter table this autopilot emulates (a subclass emulating another autopilot has its own)."""
        return px4_params(config)

    def _default_takeoff_alt_m(self) -> float:
        return self.params["MIS_TAKEOFF_ALT"]

    @property
    def signing(self) -> bool:
        """MAVLink 2 signing is on (the key itself is never exposed)."""
        return self._transport.signing is not None

    def __repr__(self) -> str:
        return f"SimAutopilot(listen={self.listen_addr}, send_to={self.send_to}, signing={self.signing})"

    # --- lifecycle ------------------------------------------------------------------------------

    def reset(self, start_enu_m, yaw_enu_rad: float = 0.0) -> None:
        """Reboot: disarmed on the ground at start_enu_m (its z is ignored), AUTO.LOITER, full battery."""
        start = np.asarray(start_enu_m, dtype=float).reshape(3)
        self.quad.reset((start[0], start[1], 0.0), yaw_enu_rad=yaw_enu_rad, on_ground=True)
        self._n_phys = 0
        self._t_goal_s = 0.0
        self.home_enu_m = np.array([start[0], start[1], 0.0])
        self.home_yaw_enu_rad = float(yaw_enu_rad)
        self.mode: tuple[int, int] = MODE_LOITER
        self._mode_after_disarm: tuple[int, int] = MODE_LOITER
        self.armed = False
        self.failsafe = False
        self.crash: CrashReport | None = None
        self.landed_state = LANDED_ON_GROUND
        self._ground_since_s: float | None = 0.0
        self._air_since_s: float | None = None
        self._landed_since_s = 0.0
        self._armed_at_s = 0.0
        self._took_off_since_arm = False
        self._setpoint: Setpoint | None = None
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw = float(yaw_enu_rad)
        self._takeoff_xy = tuple(self.home_enu_m[:2].tolist())
        self._vel_int = [0.0, 0.0, 0.0]
        self._takeoff_alt_m = self._default_takeoff_alt_m()
        self._rates_sp_flu = (0.0, 0.0, 0.0)
        self._thrust_sp = 0.0
        self._q_sp = tuple(quat_from_yaw_enu(yaw_enu_rad).tolist())
        self._att_target_mask = 0
        self._battery_used_mah = 0.0
        self._statustext_id = 0
        self._imu_last_vel = np.zeros(3)
        self._sticks: manual.Sticks | None = None
        self._stick_hold_stale = False
        self.mission = MissionServer()
        # Every mode, arm, take-off, land or reposition request that arrived, and from where:
        # (sim time, link, source system, source component, MAV_CMD or "SET_MODE", MAV_RESULT).
        self.command_log: list[tuple[float, str, int, int, int | str, int]] = []
        self.statustexts: list[tuple[float, int, str]] = []
        self._telem: TelemetryView | None = None
        self._telem_state = None
        self._streams = self._make_streams()

    def close(self) -> None:
        self.stop()
        self._transport.close()
        if self._gcs_transport is not None:
            self._gcs_transport.close()

    def __enter__(self) -> SimAutopilot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def time_s(self) -> float:
        """Sim time since boot."""
        return self._n_phys * self._pdt

    @property
    def goal_time_s(self) -> float:
        """The sim time `step` has been asked to reach (time_s is that, to the nearest physics step)."""
        return self._t_goal_s

    @property
    def state(self):
        """The vehicle's true state (QuadState); safe to read from another thread while `run` steps."""
        with self._lock:
            return self.quad.state

    # --- lockstep --------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the simulation by dt_s: read UDP input, control, integrate, send due telemetry."""
        if not (dt_s >= 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"SimAutopilot.step: dt_s = {dt_s}; expected a finite duration >= 0")
        with self._lock:
            self._t_goal_s += dt_s
            n_goal = int(round(self._t_goal_s / self._pdt))
            while self._n_phys < n_goal:
                k = min(self._steps_per_tick, n_goal - self._n_phys)
                self._receive()
                rates, thrust = self._control(k * self._pdt)
                self.quad.step_flu(rates, thrust, k * self._pdt)
                self._n_phys += k
                self._after_physics(k * self._pdt)
                self._send_due()
            if isinstance(self.clock, ManualClock):
                self.clock.sleep_until(self.time_s)

    def advance_to(self, t_s: float) -> None:
        """Lockstep until sim time t_s (to the nearest physics step); no-op if already there."""
        self.step(max(t_s - self._t_goal_s, 0.0))

    def poll(self) -> None:
        """Read and answer pending UDP input without advancing time."""
        with self._lock:
            self._receive()

    # --- real time -------------------------------------------------------------------------------

    def run(self, stop_event: threading.Event, speed: float = 1.0) -> None:
        """Run against `clock` at `speed` x real time until stop_event is set (overruns counted, not fatal)."""
        if not (speed > 0.0 and math.isfinite(speed)):
            raise ValueError(f"SimAutopilot.run: speed = {speed}; expected > 0")
        tick_s = self._steps_per_tick * self._pdt
        next_wall = self.clock.now()
        while not stop_event.is_set():
            try:
                self.step(tick_s)
            except Exception as exc:  # noqa: BLE001 - a bug must not silence the autopilot for good
                self.step_errors += 1
                self.last_error = f"step: {type(exc).__name__}: {exc}"
            next_wall += tick_s / speed
            late = self.clock.now() - next_wall
            if late > tick_s / speed:  # more than a whole tick behind (sleep jitter below that is normal)
                self.overruns += 1
                self.max_overrun_s = max(self.max_overrun_s, late)
                if late > 0.25:  # far behind (a stall): resynchronise instead of racing to catch up
                    next_wall = self.clock.now()
            self.clock.sleep_until(next_wall)

    def start(self, speed: float = 1.0) -> None:
        """Run in a daemon thread (real time)."""
        if self._thread is not None:
            raise RuntimeError("SimAutopilot.start: already running")
        self._stop_event = threading.Event()
        self._thread = threading.Thread(target=self.run, args=(self._stop_event, speed), name="sim-autopilot",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None and self._stop_event is not None:
            self._stop_event.set()
            self._thread.join(timeout=5.0)
        self._thread = None
        self._stop_event = None

    # --- UDP -------------------------------------------------------------------------------------

    @property
    def bad_data(self) -> int:
        """Datagrams or frames that did not parse (garbage, CRC, length)."""
        return self._transport.bad_data

    @property
    def signature_rejected(self) -> int:
        """Unsigned, wrongly signed or replayed messages while signing is on."""
        return self._transport.signature_rejected

    def _transports(self) -> list[UdpTransport]:
        return [self._transport] if self._gcs_transport is None else [self._transport, self._gcs_transport]

    def _receive(self) -> None:
        for transport in self._transports():
            for msg, peer in transport.receive(self.time_s):
                try:
                    if self.on_message is not None:
                        self.on_message(self.time_s, peer.link, msg)
                    self._forward(msg, peer)
                    self._handle(msg, peer)
                except Exception as exc:  # noqa: BLE001 - one message must not take the autopilot down
                    self.handler_errors += 1
                    self.last_error = f"{msg.get_type()}: {type(exc).__name__}: {exc}"
        for peer, reply in self.mission.tick(self.time_s):
            self._send(reply, peer=peer)

    def _send(self, msg, gcs_only: bool = False, peer: Peer | None = None) -> None:
        if peer is not None:
            (self._gcs_transport if peer.link == "gcs" and self._gcs_transport is not None
             else self._transport).send(msg, gcs_only, peer)
            return
        for transport in self._transports():
            transport.send(msg, gcs_only)

    def _forward(self, msg, peer: Peer) -> None:
        """PX4's Mavlink::forward_message: a message not addressed to this autopilot alone goes on to the other link,
        to the peers that have been heard with the target's ids (all of them for a broadcast); heartbeats stay, and a
        STATUSTEXT goes to ground stations only. The bytes go as they came (sender ids, signature)."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if len(peer.seen) < 64:
            peer.seen.add((sysid, compid))
        if self._gcs_transport is None or msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return
        tsys = int(getattr(msg, "target_system", 0) or 0)
        tcomp = int(getattr(msg, "target_component", 0) or 0)
        if tsys == SYSTEM_ID and tcomp == COMPONENT_ID:
            return
        other = self._gcs_transport if peer.link != "gcs" else self._transport
        targets = [p for p in other.peers.values()
                   if tsys == 0 or (tsys, tcomp) in p.seen or (tcomp == 0 and any(s == tsys for s, _ in p.seen))]
        if targets:
            self.forwarded += 1
            other.send_raw(bytes(msg.get_msgbuf()), msg.get_msgId() == mavlink.MAVLINK_MSG_ID_STATUSTEXT, targets)

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT to ground-station links only (PX4; STATUSTEXT_GCS_ONLY), in 50-character chunks."""
        self.statustexts.append((self.time_s, severity, text))
        if self.on_statustext is not None:
            self.on_statustext(severity, text)
        raw = text.encode("utf-8")
        chunks = [raw[i:i + 50] for i in range(0, max(len(raw), 1), 50)]
        for seq, chunk in enumerate(chunks):
            self._send(mavlink.MAVLink_statustext_message(severity, chunk, self._statustext_id, seq),
                       gcs_only=self.STATUSTEXT_GCS_ONLY)
        self._statustext_id = (self._statustext_id + 1) % 65536

    # --- message handling --------------------------------------------------------------------------

    def _handle(self, msg, peer: Peer) -> None:
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.type == mavlink.MAV_TYPE_GCS:
                peer.is_gcs = True
            return
        target = getattr(msg, "target_system", getattr(msg, "target", 0))
        if target not in (0, SYSTEM_ID):
            return
        # A message for another component of this system (the companion) is the forwarding's, not ours (PX4 Commander).
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return
        if mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._command(msg.command, params, msg, peer, mavlink.MAV_FRAME_GLOBAL)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_INT:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            self._command(msg.command, params, msg, peer, int(msg.frame))
        elif mid == mavlink.MAVLINK_MSG_ID_SET_MODE:
            result = self._set_mode_request(msg.base_mode, *decode_px4_custom_mode(msg.custom_mode))
            self._log_command("SET_MODE", result, msg, peer)
            self._ack(mavlink.MAV_CMD_DO_SET_MODE, result, msg, peer)
        elif mid == mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL:
            self._sticks = manual.sticks_from_manual_control(msg, self.time_s)
        elif mid in _MISSION_HANDLERS:
            for reply in _MISSION_HANDLERS[mid](self, msg, peer):
                self._send(reply, peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            self._on_attitude_target(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_position_target(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:  # a request: answer with our clock, echoing theirs
                self._send(mavlink.MAVLink_timesync_message(int(self.time_s * 1e9), msg.ts1), peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for i, name in enumerate(self._specs):
                self._send(self._param_value(name, i), peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            names = list(self._specs)
            name = msg.param_id.rstrip("\x00") if msg.param_index < 0 else (
                names[msg.param_index] if msg.param_index < len(names) else "")
            if name in self._specs:
                self._send(self._param_value(name, names.index(name)), peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_SET:
            self._param_set(msg, peer)

    def _log_command(self, command: int | str, result: int, msg, peer: Peer) -> None:
        self.command_log.append((self.time_s, peer.link, msg.get_srcSystem(), msg.get_srcComponent(), command, result))

    def _mission_set_current(self, msg, peer: Peer) -> list:
        if not self.mission.set_current(int(msg.seq)):
            self.statustext(mavlink.MAV_SEVERITY_ERROR, "WPCUR cmd: not updated")
            return []
        return [self.mission.mission_current()]

    def _reposition(self, p: tuple, frame: int, is_int: bool) -> int:
        """MAV_CMD_DO_REPOSITION as stock PX4: only with the change-mode flag (param2 bit 0; else UNSUPPORTED), then
        Hold, flying to lat/lon (NaN: where it is) at the altitude (AMSL in MAV_FRAME_GLOBAL[_INT], above home in the
        RELATIVE_ALT frames; NaN: its own), heading param4 degrees (NaN: keep). On the ground only the mode changes."""
        flags = whole_command_param(p[1], 0xFFFF)
        if flags is None or flags & ~REPOSITION_CHANGE_MODE or not flags & REPOSITION_CHANGE_MODE:
            return mavlink.MAV_RESULT_UNSUPPORTED
        int_frames = (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        rel_frames = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if frame not in (mavlink.MAV_FRAME_GLOBAL,) + rel_frames + int_frames[:1]:
            return mavlink.MAV_RESULT_DENIED
        lat, lon, alt = p[4], p[5], p[6]
        if is_int and (lat == INT32_MAX or lon == INT32_MAX):  # COMMAND_INT's "x, y unused"
            lat = lon = math.nan
        if any(math.isinf(v) for v in (lat, lon, alt, p[3])):
            return mavlink.MAV_RESULT_DENIED
        here = self.quad.state.pos_enu_m
        target = [float(here[0]), float(here[1]), float(here[2])]
        if math.isfinite(lat) and math.isfinite(lon):
            scale = 1.0 if is_int else 1e7      # COMMAND_INT: degrees * 1e7 already; COMMAND_LONG: degrees
            lat_e7, lon_e7 = lat * scale, lon * scale
            if abs(lat_e7) > 90e7 or abs(lon_e7) > 180e7:
                return mavlink.MAV_RESULT_DENIED
            target[0], target[1] = enu_from_lat_lon(lat_e7, lon_e7)
        if math.isfinite(alt):
            target[2] = self.home_enu_m[2] + (alt if frame in rel_frames else alt - HOME_ALT_AMSL_M)
        result = self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *MODE_LOITER)
        if result == mavlink.MAV_RESULT_ACCEPTED and self.armed and self.landed_state != LANDED_ON_GROUND:
            self._hold_pos = tuple(target)
            if math.isfinite(p[3]):
                self._hold_yaw = math.radians(90.0 - p[3])   # param4: heading, degrees clockwise from north
        return result

    def _ack(self, command: int, result: int, msg, peer: Peer) -> None:
        self._send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()), peer=peer)

    def _command(self, command: int, p: tuple, msg, peer: Peer, frame: int) -> None:
        if command == mavlink.MAV_CMD_DO_REPOSITION:
            result = self._reposition(p, frame, msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_INT)
        elif command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = whole_command_param(p[0], 0xFFFF)
            result = (mavlink.MAV_RESULT_ACCEPTED if seq is not None and self.mission.set_current(seq)
                      else mavlink.MAV_RESULT_DENIED)
            self._ack(command, result, msg, peer)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self._send(self.mission.mission_current(), peer=peer)
            return
        elif command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - FORCE_MAGIC) < 0.5
            if not math.isfinite(p[0]):
                result = mavlink.MAV_RESULT_DENIED
            else:
                result = self._arm_request(force) if p[0] > 0.5 else self._disarm_request(force)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = [whole_command_param(v, 255) for v in p[:3]]
            result = (mavlink.MAV_RESULT_DENIED if None in mode  # PX4: an invalid mode is DENIED
                      else self._set_mode_request(*mode))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt_amsl = p[6]
            self._takeoff_alt_m = (self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(alt_amsl)
                                   else max(alt_amsl - HOME_ALT_AMSL_M, 0.5))
            result = self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *MODE_TAKEOFF)
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *MODE_LAND)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = whole_command_param(p[0], MAX_MSG_ID)
            result = (mavlink.MAV_RESULT_DENIED if msg_id is None or not math.isfinite(p[1])
                      else self._set_interval(msg_id, p[1]))
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = (whole_command_param(p[0], MAX_MSG_ID) if command == mavlink.MAV_CMD_REQUEST_MESSAGE
                      else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            if msg_id is None:
                self._ack(command, mavlink.MAV_RESULT_DENIED, msg, peer)
                return
            reply = self._build_message(msg_id)
            self._ack(command, mavlink.MAV_RESULT_ACCEPTED if reply is not None else mavlink.MAV_RESULT_UNSUPPORTED,
                      msg, peer)
            if reply is not None:  # PX4 acks, then answers at once
                self._send(reply, peer=peer)
            return
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        if command in MODE_AND_ARM_COMMANDS:
            self._log_command(command, result, msg, peer)
        self._ack(command, result, msg, peer)

    def _build_message(self, msg_id: int):
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return messages.autopilot_version()
        s = self._streams.find(msg_id)
        return s.build() if s is not None else None

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        known = self._streams.set_interval(msg_id, interval_us, self.time_s)
        return mavlink.MAV_RESULT_ACCEPTED if known else mavlink.MAV_RESULT_UNSUPPORTED

    # --- params ------------------------------------------------------------------------------------

    def _param_value(self, name: str, index: int):
        return param_value_message(self._specs, self.params, name)

    def _param_set(self, msg, peer: Peer) -> None:
        name = msg.param_id.rstrip("\x00")
        if name not in self._specs:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Parameter {name} not found")
            return
        value, warnings = param_set_value(self._specs[name], name, self.params[name], msg.param_value, msg.param_type)
        for warning in warnings:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, warning)
        self.params[name] = value
        self._send(self._param_value(name, list(self._specs).index(name)), peer=peer)

    # --- setpoints ---------------------------------------------------------------------------------

    def _on_attitude_target(self, msg) -> None:
        previous = self._setpoint.thrust_norm if self._setpoint is not None else self.config.airframe.hover_thrust
        sp = setpoints.attitude_target(msg, self.time_s, self.params, previous)
        if sp is not None:
            self._setpoint = sp

    def _on_position_target(self, msg) -> None:
        try:
            sp = setpoints.position_target(msg, self.time_s, float(yaw_from_quat_enu_flu(self.quad.state.q_enu_flu)))
        except setpoints.SetpointOutOfLimits:
            self.setpoints_rejected += 1
            return
        if sp is not None:
            self._setpoint = sp


# The mission protocol's messages -> MissionServer (each returns the replies for the sender).
_MISSION_HANDLERS = {
    mavlink.MAVLINK_MSG_ID_MISSION_COUNT: lambda ap, msg, peer: ap.mission.on_count(msg, peer, ap.time_s),
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT: lambda ap, msg, peer: ap.mission.on_item(msg, peer, ap.time_s),
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM: lambda ap, msg, peer: ap.mission.on_item(msg, peer, ap.time_s),
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: lambda ap, msg, peer: ap.mission.on_request_list(msg),
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT: lambda ap, msg, peer: ap.mission.on_request(msg),
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST: lambda ap, msg, peer: ap.mission.on_request(msg),
    mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: lambda ap, msg, peer: ap.mission.on_clear_all(msg),
    mavlink.MAVLINK_MSG_ID_MISSION_ACK: lambda ap, msg, peer: ap.mission.on_ack(msg) or [],
    mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT: lambda ap, msg, peer: ap._mission_set_current(msg, peer),
}
