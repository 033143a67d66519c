"""`MavlinkLink`: one MAVLink connection to one autopilot (pymavlink transport), owned by one thread; its
contract for the flight loop (poll, setpoints, blocking commands) is in the package docstring (__init__.py)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.clock import Clock
from mavrl_deploy.config import MavlinkConfig
from mavrl_deploy.mavlink import setpoints
from mavrl_deploy.mavlink.commands import FORCE_ARM_MAGIC, IN_PROGRESS_TIMEOUTS, LATE_TEXT_S, PendingCommand, resolve_commands
from mavrl_deploy.mavlink.dialects import ArduPilotDialect, Px4Dialect, make_dialect
from mavrl_deploy.mavlink.errors import HeartbeatTimeout, MavlinkError
from mavrl_deploy.mavlink.mission import HomeGlobal, MissionDownload, MissionError
from mavrl_deploy.mavlink.modes import FlightMode
from mavrl_deploy.mavlink.parser import TelemetryParser
from mavrl_deploy.mavlink.peer_lock import PeerLock
from mavrl_deploy.mavlink.signing import install_strict_check, load_signing_key
from mavrl_deploy.mavlink.telemetry import LinkStats, Telemetry
from mavrl_deploy.mavlink.wire import mav_cmd_name, mavlink, mavutil
from mavrl_deploy.records import RateThrustCommand

log = logging.getLogger(__name__)

# A flood of messages (or random bytes) must not hold the flight loop inside poll().
MAX_MESSAGES_PER_POLL = 2000
# Streams PX4's companion link sends that Telemetry does not read (HIGHRES_IMU ~45 Hz, docs/px4.md; ALTITUDE and
# ATTITUDE_TARGET, 10 Hz from mavrl sim): each costs the loop a full pymavlink decode. Not GLOBAL_POSITION_INT or VFR_HUD, which a
# ground station sharing a router's endpoint would miss on its map and HUD.
UNREAD_STREAMS = (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ALTITUDE,
                  mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET)
# ArduPilot parameters read on connect: the lean limit (centidegrees) and the ground station's system id.
ARDUPILOT_PARAMS_READ = ("ANGLE_MAX", "SYSID_MYGCS")
# Snapshots held for the caller while a blocking call polls (about 2 s of PX4's streams).
MAX_CARRIED_SNAPSHOTS = 500
# The autopilot's clock may run slower than ours by at most this much (s per s): PX4 SITL in the


@dataclass(frozen=True)
class AutopilotInfo:
    """Who answered: from the autopilot's heartbeat."""

    system: int
    component: int
    autopilot: str                      # "px4" / "ardupilot"
    vehicle_type: int                   # MAV_TYPE (2 = quadrotor)


class MavlinkLink:
    """One MAVLink connection to one autopilot (see the module docstring for the contract)."""

    def __init__(self, cfg: MavlinkConfig, clock: Clock, connection=None) -> None:
        """Open `cfg.url` (udpin:/udpout:/tcp:/serial device) unless an open pymavlink `connection`
        is given. Signing is set up at once when `cfg.signing_key_file` is set."""
        self.cfg = cfg
        self._clock = clock
        if connection is None:
            try:
                connection = mavutil.mavlink_connection(
                    cfg.url, baud=cfg.baud, source_system=cfg.source_system, source_component=cfg.source_component,
                    autoreconnect=True, robust_parsing=True)
            except Exception as exc:   # pymavlink raises OSError, SerialException, ValueError
                raise MavlinkError(f"{cfg.url}: cannot open the MAVLink connection: {exc}") from exc
        self._conn = connection
        self._conn.mav.robust_parsing = True
        # UDP: every datagram holds whole messages, so a partial message never continues in the next
        # one. pymavlink parses UDP as a byte stream; a garbage datagram whose length byte promises
        # more would then swallow the autopilot's next datagrams. We parse datagram by datagram.
        self._udp = isinstance(connection, mavutil.mavudp) and all(
            hasattr(connection.mav, a) for a in ("buf", "buf_index", "expected_length", "have_prefix_error"))
        # udpin: pymavlink would remember every sender and send to all of them; we lock to the autopilot's.
        self._peer_lock = PeerLock(cfg.target_system) if self._udp and getattr(connection, "udp_server", False) \
            else None
        self._datagram_addr = None               # the sender of the datagram being parsed (udpin)
        if self._peer_lock is not None:
            self._conn.write = self._write_to_autopilot
        self.stats = LinkStats()
        self._parser = TelemetryParser(cfg.target_system, cfg.target_component, cfg.autopilot, self.stats)
        self._parser.set_our_ids(cfg.source_system, cfg.source_component)
        self._t0 = clock.now()
        self._next_heartbeat = -math.inf
        self._pending: list[PendingCommand] = []
        self._carry: list[Telemetry] = []
        self._silence_wanted = False            # request_telemetry_streams ran with cfg.silence_streams
        self._silenced: set[int] = set()        # message ids we turned off (restore_streams turns them back on)
        self._dialect: Px4Dialect | ArduPilotDialect | None = None
        self.signing = False
        self._text_id = 0                       # STATUSTEXT id of the last chunked text (0: a text in one message)
        self._gcs_warned = False                # the SYSID_MYGCS warning was logged
        if cfg.signing_key_file:
            self.setup_signing(cfg.signing_key_file)

    def __repr__(self) -> str:          # never shows the signing key
        return f"MavlinkLink({self.cfg.url!r}, autopilot={self._parser.autopilot!r}, signing={self.signing})"

    # -- lifecycle ---------------------------------------------------------------------------------

    def setup_signing(self, key_file: str | Path) -> None:
        """Sign everything we send and reject unsigned or wrongly signed incoming messages."""
        key = load_signing_key(key_file)
        self._conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None)
        # pymavlink's own check trusts the timestamp before the HMAC: one forged packet would lock us out.
        install_strict_check(self._conn.mav)
        self.signing = True

    def close(self) -> None:
        try:
            self.restore_streams()
        except Exception:  # a dead link cannot be told anything; the autopilot's reboot restores them
            pass
        try:
            self._conn.close()
        except Exception:  # closing a dead serial port may raise; nothing to do about it
            pass

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state -------------------------------------------------------------------------------------

    @property
    def telemetry(self) -> Telemetry | None:
        """The latest snapshot, or None before the autopilot's first heartbeat."""
        return self._parser.snapshot() if self._parser.have_heartbeat else None

    @property
    def mode(self) -> FlightMode:
        return self._parser.mode

    @property
    def dialect(self) -> Px4Dialect | ArduPilotDialect:
        """The autopilot's dialect; raises MavlinkError before its heartbeat (or UnsupportedAutopilot)."""
        if self._dialect is None:
            if not self._parser.have_heartbeat and self._parser.forced_autopilot is None:
                raise MavlinkError(f"{self.cfg.url}: no autopilot heartbeat yet; call wait_heartbeat() first")
            self._dialect = make_dialect(self._parser.autopilot, self.cfg)
        return self._dialect

    @property
    def statustexts(self) -> list[tuple[float, int, str]]:
        """Recent STATUSTEXTs from the autopilot: (receipt time, severity, text)."""
        return [(t, severity, text.strip()) for t, severity, text in self._parser.statustexts]

    # -- receive -----------------------------------------------------------------------------------

    def fileno(self) -> int | None:
        """The descriptor the autopilot's bytes arrive on (UDP socket, serial port, TCP), to wait on; None for a
        transport without one (a tlog file)."""
        port = getattr(self._conn, "port", None)
        try:
            return int(port.fileno()) if port is not None and hasattr(port, "fileno") else None
        except (OSError, ValueError, AttributeError):
            return None

    def poll(self, max_messages: int = MAX_MESSAGES_PER_POLL) -> list[Telemetry]:
        """Heartbeat if due, drain the socket (up to max_messages), resend/resolve commands; never blocks, never
        raises."""
        now = self._clock.now()
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = now + 1.0 / self.cfg.heartbeat_hz
        out, self._carry = self._carry, []      # snapshots a blocking wait() polled on the caller's behalf
        for _ in range(min(max_messages, MAX_MESSAGES_PER_POLL)):
            try:
                msg = self._recv_datagram_bounded() if self._udp else self._conn.recv_msg()
            except Exception:  # transport errors (serial unplugged, socket closed): count, retry next poll
                self.stats.read_errors += 1
                break
            if msg is None:
                break
            lock = self._peer_lock
            if lock is not None:
                was = lock.locks
                if not lock.accepts(msg, self._datagram_addr, self._clock.now()):
                    self.stats.foreign_address += 1
                    mtype = msg.get_type()
                    if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN") or msg.get_srcSystem() != self.cfg.target_system:
                        self._parser.handle(msg, self._clock.now())   # counted by kind; never changes telemetry
                    continue
                self.stats.peer_locks += lock.locks - was
            try:
                changed = self._parser.handle(msg, self._clock.now())
            except Exception:  # a message whose fields break our decoding is malformed input, not a crash
                self.stats.bad_data += 1
                continue
            if changed:
                out.append(self._parser.snapshot())
        self._resolve_commands(self._clock.now())
        self._silence_attitude()
        if not self._gcs_warned and self.taken_for_gcs:
            self._gcs_warned = True
            log.warning("%s: our system id %d is the autopilot's SYSID_MYGCS: ArduPilot takes our heartbeat for the "
                        "ground station's ([mavlink] source_system; docs/ardupilot.md)", self.cfg.url,
                        self.cfg.source_system)
        return out

    def wait_heartbeat(self, timeout_s: float | None = None) -> AutopilotInfo:
        """Poll until the autopilot's heartbeat arrives (sending ours meanwhile); choose the dialect."""
        timeout_s = self.cfg.heartbeat_timeout_s if timeout_s is None else timeout_s
        deadline = self._clock.now() + timeout_s
        while not self._parser.have_heartbeat:
            self._keep(self.poll())
            if self._parser.have_heartbeat:
                break
            now = self._clock.now()
            if now >= deadline:
                st = self.stats
                heard = (f"heard {st.messages} message(s), {st.foreign_system} from other system ids "
                         f"{sorted(st.foreign_system_ids)}, {st.bad_data} malformed, {st.signature_rejected} "
                         f"rejected by signing")
                raise HeartbeatTimeout(f"{self.cfg.url}: no heartbeat from autopilot system {self.cfg.target_system} "
                                       f"within {timeout_s:.1f} s ({heard})")
            self._clock.sleep_until(now + 0.005)
        dialect = self.dialect
        return AutopilotInfo(self.cfg.target_system, self._parser.autopilot_component or 0, dialect.name,
                             int(self._parser.vehicle_type or 0))

    # -- commands ----------------------------------------------------------------------------------

    def send_command(self, command: int, params: tuple[float, ...] = (), label: str = "") -> PendingCommand:
        """Send COMMAND_LONG (up to 7 params) and return its PendingCommand; poll() resolves it."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        now = self._clock.now()
        pending = PendingCommand(command, label or mav_cmd_name(command), p, now, now)
        self._send_command_long(pending, confirmation=0)
        self._pending.append(pending)
        return pending

    def wait(self, pending: PendingCommand, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """Block (polling) until `pending` is answered; raise CommandRejected / CommandTimeout."""
        # A hard bound even if the autopilot keeps answering IN_PROGRESS.
        deadline = self._clock.now() + (self.cfg.command_retries + 1 + IN_PROGRESS_TIMEOUTS) * self.cfg.command_timeout_s
        while not pending.done:
            self._keep(self.poll())
            if pending.done:
                break
            if self._clock.now() > deadline:
                pending.timed_out = True
                break
            if on_wait is not None:
                on_wait()
            self._clock.sleep_until(self._clock.now() + 0.005)
        if pending.result is not None and not pending.accepted and not pending.text:
            # PX4 sends the STATUSTEXT that explains a rejection just after the COMMAND_ACK (fixture).
            until = self._clock.now() + LATE_TEXT_S
            while not pending.text and self._clock.now() < until:
                self._keep(self.poll())
                pending.text = self._recent_text(pending.first_sent_t_s)
                self._clock.sleep_until(self._clock.now() + 0.005)
        err = pending.error()
        if err is not None:
            raise err
        return pending

    def set_mode(self, mode_name: str, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """DO_SET_MODE in this autopilot's encoding; blocks until accepted (raises otherwise).
        PX4 refuses OFFBOARD in the air unless setpoints are streaming: pass on_wait to stream them."""
        params = self.dialect.mode_params(mode_name)
        return self.wait(self.send_command(mavlink.MAV_CMD_DO_SET_MODE, params,
                                           f"MAV_CMD_DO_SET_MODE({mode_name})"), on_wait)

    def set_companion_mode(self, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """OFFBOARD (PX4) or GUIDED / GUIDED_NOGPS (ArduPilot)."""
        return self.set_mode(self.dialect.companion_mode, on_wait)

    def land(self, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """Hand the vehicle to the autopilot's own landing mode (AUTO.LAND / LAND)."""
        return self.set_mode(self.dialect.land_mode, on_wait)

    def arm(self, force: bool = False, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        params = (1.0, FORCE_ARM_MAGIC if force else 0.0)
        return self.wait(self.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params,
                                           "MAV_CMD_COMPONENT_ARM_DISARM(arm)"), on_wait)

    def disarm(self, force: bool = False, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        params = (0.0, FORCE_ARM_MAGIC if force else 0.0)
        return self.wait(self.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params,
                                           "MAV_CMD_COMPONENT_ARM_DISARM(disarm)"), on_wait)

    def request_message_interval(self, message_id: int, rate_hz: float) -> PendingCommand:
        """MAV_CMD_SET_MESSAGE_INTERVAL (non-blocking); rate_hz <= 0 stops the stream."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        return self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), interval_us),
                                 f"MAV_CMD_SET_MESSAGE_INTERVAL({message_id} at {rate_hz:g} Hz)")

    def request_param(self, name: str) -> bool:
        """PARAM_REQUEST_READ by name (non-blocking); the value lands in param(name) when the autopilot answers."""
        self._parser.params_wanted.add(name)
        return self._send(lambda: self._conn.mav.param_request_read_send(
            self.cfg.target_system, self.cfg.target_component, name.encode(), -1))

    def param(self, name: str) -> float | None:
        """The autopilot's value of a parameter asked for with request_param(), None until it arrived."""
        return self._parser.params.get(name)

    @property
    def taken_for_gcs(self) -> bool:
        """ArduPilot counts our heartbeat as its ground station's (our system id is its SYSID_MYGCS): the GCS failsafe
        would then watch us, and a real ground station's loss would go unseen. False until SYSID_MYGCS is read."""
        return self.param("SYSID_MYGCS") == float(self.cfg.source_system)

    def request_message(self, message_id: int) -> PendingCommand:
        """MAV_CMD_REQUEST_MESSAGE (non-blocking), e.g. HOME_POSITION (242) once at start."""
        return self.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(message_id),),
                                 f"MAV_CMD_REQUEST_MESSAGE({message_id})")

    def request_telemetry_streams(self, kinematic_hz: float = 50.0) -> list[PendingCommand]:
        """Ask for what Telemetry needs at useful rates (non-blocking; PX4 and ArduPilot ACK these), and with
        cfg.silence_streams turn off what it does not read (ATTITUDE later: see _silence_attitude)."""
        pending = [self.request_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, kinematic_hz),
                   self.request_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, kinematic_hz),
                   self.request_message_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
                   self.request_message_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
                   self.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)]
        if self._parser.autopilot == "ardupilot":
            # The lean limit bounds our attitude targets; SYSID_MYGCS tells whether our heartbeat would count as
            # the ground station's. (The streams above are what ArduCopter sends a link only when asked.)
            for name in ARDUPILOT_PARAMS_READ:
                self.request_param(name)
        if self.cfg.silence_streams:
            self._silence_wanted = True
            pending += [self._silence(msg_id) for msg_id in UNREAD_STREAMS]
        return pending

    def _silence(self, msg_id: int) -> PendingCommand:
        self._silenced.add(msg_id)
        return self.request_message_interval(msg_id, 0.0)

    def _silence_attitude(self) -> None:
        """ATTITUDE (~90 Hz on PX4's companion link, one message a tick) once ATTITUDE_QUATERNION, which carries the
        same attitude exactly and the same rates, is seen: an autopilot that never sends the quaternion keeps it."""
        if (self._silence_wanted and self._parser.have_quaternion
                and mavlink.MAVLINK_MSG_ID_ATTITUDE not in self._silenced):
            self._silence(mavlink.MAVLINK_MSG_ID_ATTITUDE)

    def restore_streams(self) -> None:
        """Give the streams request_telemetry_streams turned off their default rates back (SET_MESSAGE_INTERVAL 0,
        sent once, unacknowledged: the link is closing); close() calls it."""
        for msg_id in sorted(self._silenced):
            self._send(lambda m=msg_id: self._conn.mav.command_long_send(
                self.cfg.target_system, self.cfg.target_component, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                float(m), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        self._silenced.clear()

    # -- the ground station: mission, commands for us, STATUSTEXT ---------------------------------------

    @property
    def home_global(self) -> HomeGlobal | None:
        """HOME_POSITION on the globe (None before it arrived): what mission goals are placed against."""
        return self._parser.home_global

    @property
    def mission_current(self) -> tuple[int, int] | None:
        """The autopilot's MISSION_CURRENT (seq, total; total 0xFFFF = no mission), None before one arrived."""
        return self._parser.mission_current

    def read_mission(self, on_wait: Callable[[], None] | None = None) -> list:
        """Download the autopilot's mission (MISSION_ITEM_INT messages, in order), polling until it is in (calling
        `on_wait` meanwhile, so the caller keeps streaming); raises MissionError when the autopilot refuses or stops
        answering (MissionDownload's retries)."""
        download = MissionDownload(self.cfg.target_system, self.cfg.target_component)
        self._parser.mission_msgs.clear()
        for msg in download.start(self._clock.now()):
            self.send_message(msg)
        while download.active:
            self._keep(self.poll())
            now = self._clock.now()
            while self._parser.mission_msgs and download.active:
                _, msg = self._parser.mission_msgs.popleft()
                for reply in download.on_message(msg, now):
                    self.send_message(reply)
            for reply in download.tick(now):
                self.send_message(reply)
            if not download.active:
                break
            if on_wait is not None:
                on_wait()
            self._clock.sleep_until(now + 0.005)
        if download.error:
            raise MissionError(f"{self.cfg.url}: {download.error}")
        return list(download.items)

    def take_commands(self) -> list:
        """The COMMAND_LONG / COMMAND_INT messages addressed to our component since the last call (the caller
        acts on them and answers each with ack_command)."""
        out = [msg for _, msg in self._parser.commands_for_us]
        self._parser.commands_for_us.clear()
        return out

    def ack_command(self, msg, result: int) -> bool:
        """COMMAND_ACK for a command someone sent us, to its sender."""
        return self._send(lambda: self._conn.mav.command_ack_send(
            int(msg.command), int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def send_statustext(self, severity: int, text: str) -> bool:
        """STATUSTEXT from our component (the autopilot forwards it to the ground station; PX4 only to links
        that sent a GCS heartbeat): MAVLink 2 chunks of 50 bytes sharing an id, as PX4 sends them."""
        raw = text.encode("utf-8", "replace")[:50 * 255]
        chunks = [raw[i:i + 50] for i in range(0, max(len(raw), 1), 50)]
        self._text_id = self._text_id % 65535 + 1 if len(chunks) > 1 else 0
        ok = True
        for seq, chunk in enumerate(chunks):
            ok = self._send(lambda c=chunk, n=seq: self._conn.mav.statustext_send(int(severity), c, self._text_id, n)) \
                and ok
        return ok

    def send_message(self, msg) -> bool:
        """Any pymavlink message, from our ids (the mission protocol's requests and acks)."""
        return self._send(lambda: self._conn.mav.send(msg))

    # -- setpoints ---------------------------------------------------------------------------------

    def send_rate_thrust(self, cmd: RateThrustCommand, climb_rate_m_s: float | None = None) -> bool:
        """SET_ATTITUDE_TARGET, type_mask 128 (ignore attitude): FRD body rates + thrust.

        On ArduPilot in climb-rate mode the thrust field carries `climb_rate_m_s` (the vertical
        velocity the caller wants, ENU up +); None holds altitude. Returns False (and sends nothing)
        for a non-finite command."""
        f = setpoints.rate_target(cmd)
        return self._send_attitude_target(f, cmd.thrust_norm, climb_rate_m_s)

    def send_attitude_thrust(self, q_enu_flu: np.ndarray, thrust_norm: float,
                             climb_rate_m_s: float | None = None) -> bool:
        """SET_ATTITUDE_TARGET, type_mask 7 (ignore the body rates): an attitude target (body FLU -> world
        ENU, sent as FRD -> NED) + thrust, with `climb_rate_m_s` as in send_rate_thrust(). Returns False (and
        sends nothing) for a non-finite or non-unit quaternion or a non-finite thrust."""
        return self._send_attitude_target(setpoints.attitude_target(q_enu_flu, thrust_norm), thrust_norm, climb_rate_m_s)

    def _send_attitude_target(self, f: setpoints.AttitudeTargetFields | None, thrust_norm: float,
                              climb_rate_m_s: float | None) -> bool:
        if f is None:
            self.stats.nonfinite_setpoints += 1
            return False
        thrust = self.dialect.thrust_field(thrust_norm, climb_rate_m_s)
        return self._send(lambda: self._conn.mav.set_attitude_target_send(
            self._time_boot_ms(), self.cfg.target_system, self.cfg.target_component, f.type_mask, f.q_ned_frd,
            *f.rates_frd_rad_s, thrust))

    def send_position_target(self, pos_enu_m=None, vel_enu_m_s=None, accel_enu_m_s2=None,
                             yaw_enu_rad: float | None = None, yaw_rate_enu_rad_s: float | None = None) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) from ENU values; what is None is
        ignored via type_mask. Returns False (nothing sent) if a given value is not finite."""
        f = setpoints.position_target(pos_enu_m, vel_enu_m_s, accel_enu_m_s2, yaw_enu_rad, yaw_rate_enu_rad_s)
        if f is None:
            self.stats.nonfinite_setpoints += 1
            return False
        return self._send(lambda: self._conn.mav.set_position_target_local_ned_send(
            self._time_boot_ms(), self.cfg.target_system, self.cfg.target_component, mavlink.MAV_FRAME_LOCAL_NED,
            f.type_mask, *f.values_ned, f.yaw_ned_rad, f.yaw_rate_ned_rad_s))

    # -- internals ---------------------------------------------------------------------------------

    def _recv_datagram_bounded(self):
        """recv_msg() for UDP with the parser reset at each datagram boundary (see __init__).
        Returns the next message, or None once the socket is empty."""
        mav = self._conn.mav
        while True:
            if mav.buf_len() > 0:
                msg = mav.parse_char(b"")       # the next whole message left in the current datagram
                if msg is not None:
                    self._conn.post_message(msg)
                    return msg
                self.stats.bad_data += 1        # a truncated message: count it and drop it
                self.stats.bad_bytes += mav.buf_len()
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink.HEADER_LEN_V1 + 2
                mav.have_prefix_error = False
            data = self._conn.recv() if self._peer_lock is None else self._recv_addressed()
            if not data:
                return None
            msg = mav.parse_char(data)
            if msg is not None:
                self._conn.post_message(msg)
                return msg

    def _recv_addressed(self) -> bytes:
        """udpin: the next datagram, its sender kept for the peer lock; b"" once none is left. Our own recvfrom, so
        pymavlink's list of every sender is never filled."""
        try:
            data, self._datagram_addr = self._conn.port.recvfrom(65535)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""
        return data

    def _write_to_autopilot(self, buf) -> None:
        """udpin: every message we send goes to the locked autopilot address only; before the lock (no autopilot
        heartbeat accepted yet: we send nothing but our heartbeat and what a caller asks), to the last sender."""
        addr = self._peer_lock.address or self._datagram_addr
        if addr is not None:
            self._conn.port.sendto(buf, addr)

    def _keep(self, snapshots: list[Telemetry]) -> None:
        """Hold what a blocking call polled, so the caller's next poll() still gets it (bounded)."""
        self._carry.extend(snapshots)
        if len(self._carry) > MAX_CARRIED_SNAPSHOTS:
            del self._carry[:len(self._carry) - MAX_CARRIED_SNAPSHOTS]

    def _time_boot_ms(self) -> int:
        return int((self._clock.now() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _send(self, fn: Callable[[], None]) -> bool:
        try:
            fn()
        except Exception:  # serial write errors: count; the supervisor sees the consequence
            self.stats.send_errors += 1
            return False
        self.stats.sent += 1
        return True

    def _send_heartbeat(self) -> None:
        self._send(lambda: self._conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))

    def _send_command_long(self, pending: PendingCommand, confirmation: int) -> None:
        self._send(lambda: self._conn.mav.command_long_send(
            self.cfg.target_system, self.cfg.target_component, pending.command, confirmation, *pending.params))

    def _resolve_commands(self, now: float) -> None:
        self._pending = resolve_commands(self._pending, self._parser.acks, now, self.cfg.command_timeout_s,
                                         self.cfg.command_retries, self._send_command_long, self._recent_text)

    def _recent_text(self, since_t_s: float) -> str:
        texts = [text for t, severity, text in self._parser.statustexts if t >= since_t_s - 0.5 and severity <= 4]
        return texts[-1].strip() if texts else ""
