"""Fault-injection harness for the tests/test_faults_*.py files: a lossy UDP relay, a lockstep flight with it, and
a watch that measures the time from the fault to the safe state; plus the relay's own tests.

`UdpRelay` sits on the MAVLink link between the flight daemon (MavlinkLink) and the sim autopilot, as a radio
or a serial bridge would: real datagrams through real loopback sockets, dropped with a seeded probability per
direction (`loss`), all dropped while `cut` is set, and optionally rewritten (`rewrite_up` / `rewrite_down`,
e.g. an EKF reset that moves the autopilot's local frame). In lockstep it is pumped once per sim step from the
same thread, so the run stays deterministic for a seed: what the daemon sent in a tick reaches the sim at the
next step (one tick of latency), what the sim sent during a step reaches the daemon before its next tick.

`fly_faulted()` is `mavrl_deploy.dryrun.fly_lockstep` with the relay in the middle and a `SafeStateWatch`: after
`inject` first fires, it records when the vehicle (the sim's true state) is first hovering (armed, horizontal
speed below safety.brake_speed_m_s) and first landed (disarmed on the ground). Tests print those times as
`fault_time_to_safe_s[NAME]=...` lines (docs/faults.md quotes them; run with `pytest -s`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from test_flight import build_models, load_parts, mission_goal, small_config  # noqa: E402

from mavrl_deploy.flightlog.reader import FlightLogReader  # noqa: E402
from mavrl_deploy.records import Phase  # noqa: E402

INJECT_AFTER_S = 1.0        # into the avoid phase, as tests/test_failsafes.py
RESULTS_ENV = "MAVRL_FAULT_TIMES"   # if set: a file that fault tests append their `name=value` lines to


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


# --- the relay ---------------------------------------------------------------------------------------


@dataclass
class RelayStats:
    up: int = 0            # datagrams from the daemon to the autopilot
    down: int = 0          # from the autopilot to the daemon
    up_dropped: int = 0
    down_dropped: int = 0
    rewritten: int = 0


class UdpRelay:
    """A lossy MAVLink relay on 127.0.0.1: the autopilot sends to `autopilot_side` and hears from it, the daemon
    listens on `daemon_port` (udpin) and answers `daemon_side`'s address."""

    def __init__(self, daemon_port: int, seed: int = 0) -> None:
        self.autopilot_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for s in (self.autopilot_side, self.daemon_side):
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        self.daemon_addr = ("127.0.0.1", daemon_port)
        self.autopilot_addr: tuple[str, int] | None = None      # set once the sim is built (its listen port)
        self.loss = 0.0
        self.cut = False
        self.rewrite_up: Callable[[object], bool] | None = None     # msg -> True if modified (then re-packed)
        self.rewrite_down: Callable[[object], bool] | None = None
        self.stats = RelayStats()
        self._rng = random.Random(seed)
        self._parse = {"up": mavlink.MAVLink(None), "down": mavlink.MAVLink(None)}
        for p in self._parse.values():
            p.robust_parsing = True

    @property
    def address(self) -> tuple[str, int]:
        """Where the autopilot sends (its send_to)."""
        return self.autopilot_side.getsockname()

    def pump(self) -> None:
        """Forward (or drop) everything waiting on both sides; never blocks."""
        self._drain(self.daemon_side, self.autopilot_side, lambda: self.autopilot_addr, "up")
        self._drain(self.autopilot_side, self.daemon_side, lambda: self.daemon_addr, "down")

    def _drain(self, rx: socket.socket, tx: socket.socket, dest, direction: str) -> None:
        while True:
            try:
                data, _ = rx.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:          # ICMP port unreachable from an earlier send
                continue
            setattr(self.stats, direction, getattr(self.stats, direction) + 1)
            if self.cut or (self.loss > 0.0 and self._rng.random() < self.loss):
                setattr(self.stats, f"{direction}_dropped", getattr(self.stats, f"{direction}_dropped") + 1)
                continue
            rewrite = self.rewrite_up if direction == "up" else self.rewrite_down
            if rewrite is not None:
                data = self._rewrite(data, rewrite, direction)
            if dest() is not None:
                try:
                    tx.sendto(data, dest())
                except OSError:
                    pass   # a full or closed socket drops the datagram, as UDP itself would

    def _rewrite(self, data: bytes, rewrite, direction: str) -> bytes:
        """Re-pack each message `rewrite` changed with its sender's ids and sequence number (unsigned links only)."""
        try:
            msgs = self._parse[direction].parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pass what does not parse through untouched
            return data
        out = bytearray()
        changed = False
        for msg in msgs:
            if isinstance(msg, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown)):
                return data
            if rewrite(msg):
                changed = True
                self.stats.rewritten += 1
            mav = mavlink.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
            mav.seq = msg.get_seq()
            out += msg.pack(mav, force_mavlink1=False)
        return bytes(out) if changed else data

    def close(self) -> None:
        self.autopilot_side.close()
        self.daemon_side.close()


# --- the safe-state watch ----------------------------------------------------------------------------


@dataclass
class SafeStateWatch:
    """Times (sim s) from the first injection to the first hovering and first landed state of the true vehicle."""

    brake_speed_m_s: float
    t_fault: float | None = None
    t_hover: float | None = None
    t_landed: float | None = None
    max_speed_after_m_s: float = 0.0
    max_rate_after_rad_s: float = 0.0
    samples: list = field(default_factory=list)

    def observe(self, sim, t: float) -> None:
        if self.t_fault is None:
            return
        st = sim.state
        speed = float(np.hypot(st.vel_enu_m_s[0], st.vel_enu_m_s[1]))
        self.max_speed_after_m_s = max(self.max_speed_after_m_s, speed)
        self.max_rate_after_rad_s = max(self.max_rate_after_rad_s, float(np.max(np.abs(st.rates_flu_rad_s))))
        armed = sim.autopilot.armed
        if self.t_hover is None and armed and speed < self.brake_speed_m_s and st.pos_enu_m[2] > 1.0 \
                and abs(st.vel_enu_m_s[2]) < 0.3:
            self.t_hover = t
        if self.t_landed is None and not armed and st.pos_enu_m[2] < 0.05:
            self.t_landed = t

    def to_hover_s(self) -> float:
        return math.nan if self.t_hover is None or self.t_fault is None else self.t_hover - self.t_fault

    def to_landed_s(self) -> float:
        return math.nan if self.t_landed is None or self.t_fault is None else self.t_landed - self.t_fault


def report(name: str, value: float) -> None:
    """One `fault_time_to_safe_s[NAME]=value` line on stdout (and appended to $MAVRL_FAULT_TIMES if set)."""
    line = f"fault_time_to_safe_s[{name}]={value:.2f}"
    print(line)
    path = os.environ.get(RESULTS_ENV)
    if path:
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(line + "\n")


# --- a lockstep flight with the relay ------------------------------------------------------------------


@dataclass
class FaultedFlight:
    result: object
    sim: object
    loop: object
    log_path: Path
    relay: UdpRelay | None
    watch: SafeStateWatch

    def codes(self) -> list[str]:
        return self.result.event_codes()

    def logged_events(self) -> list[dict]:
        with FlightLogReader(self.log_path) as reader:
            return [m.payload for m in reader.messages(["/supervisor/event"])]


def fly_faulted(cfg, world, model_dir, tmp_path, inject=None, *, ahead_m: float = 15.0, relay: bool = False,
                relay_seed: int = 0, depth_factory=None, max_sim_s: float = 60.0, settle_s: float = 3.0,
                inject_after_s: float = INJECT_AFTER_S, policy_mpc=None, sim_setup=None,
                inject_on_ground: bool = False) -> FaultedFlight:
    """Fly one lockstep mission towards a goal ahead_m east; `inject(loop, sim, relay, t)` is called every sim
    step from inject_after_s into the avoid phase (or from the start with inject_on_ground). Returns the parts;
    the sim keeps running settle_s after the loop ends, nobody commanding, and is then closed."""
    from mavrl_deploy.dryrun import LockstepClock, free_udp_port
    from mavrl_deploy.flight.stack import build_stack
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.mavlink.link import MavlinkLink
    from mavrl_deploy.sensors.sim import LockstepDepthSource
    from sim_bridge.autopilots import sim_kind_for
    from sim_bridge.lockstep import LockstepSim

    policy, mpc = policy_mpc if policy_mpc is not None else load_parts(cfg, model_dir)
    daemon_port = free_udp_port()
    r = UdpRelay(daemon_port, seed=relay_seed) if relay else None
    send_to = r.address if r is not None else ("127.0.0.1", daemon_port)
    sim = LockstepSim(cfg, world, listen=("127.0.0.1", 0), send_to=send_to, autopilot=sim_kind_for(cfg.mavlink.autopilot))
    if r is not None:
        r.autopilot_addr = sim.autopilot.listen_addr
    if sim_setup is not None:
        sim_setup(sim)
    watch = SafeStateWatch(cfg.safety.brake_speed_m_s)
    log_path = Path(tmp_path) / "flight.mcap"
    state = {"t_avoid": None}
    try:
        clock = LockstepClock(sim)
        link = MavlinkLink(dataclasses.replace(cfg.mavlink, url=f"udpin:127.0.0.1:{daemon_port}"), clock)
        depth = LockstepDepthSource(sim) if depth_factory is None else depth_factory(sim)
        writer = FlightLogWriter(log_path, clock, cfg.logging, metadata={"kind": "fault-injection", "config": cfg.name})
        loop = build_stack(cfg, link=link, depth_source=depth, policy=policy, mpc=mpc, log=writer, clock=clock,
                           goal_enu_m=mission_goal(world, cfg, ahead_m))

        def hook(t: float) -> None:
            if r is not None:
                r.pump()
            if state["t_avoid"] is None and loop.phase == Phase.AVOID:
                state["t_avoid"] = t
            due = inject_on_ground or (state["t_avoid"] is not None and t >= state["t_avoid"] + inject_after_s)
            if inject is not None and due:
                if watch.t_fault is None:
                    watch.t_fault = t
                inject(loop, sim, r, t)
            watch.observe(sim, t)

        clock.hooks.append(hook)
        result = loop.run(max_duration_s=max_sim_s)
        # Settle with nobody commanding; the relay keeps running so the autopilot still hears nothing from us.
        dt = 0.01
        for _ in range(int(round(settle_s / dt))):
            sim.step(dt)
            hook(sim.clock.now())
        clock.hooks.clear()
        return FaultedFlight(result, sim, loop, log_path, r, watch)
    finally:
        sim.close()
        if r is not None:
            r.close()


def assert_safe_end(f: FaultedFlight, expect: str) -> None:
    """Landed (disarmed on the ground) or hovering (armed, still, well above ground); never crashed."""
    sim = f.sim
    st = sim.state
    assert sim.crash is None, sim.crash
    if expect == "landed":
        assert not sim.autopilot.armed and st.pos_enu_m[2] < 0.05, (st.pos_enu_m, sim.autopilot.armed)
    else:
        assert sim.autopilot.armed and st.pos_enu_m[2] > 1.0, (st.pos_enu_m, sim.autopilot.armed)
        assert np.linalg.norm(st.vel_enu_m_s) < 0.5, st.vel_enu_m_s


# --- the relay's own tests -----------------------------------------------------------------------------


def test_relay_drops_the_seeded_fraction_both_ways_and_cuts():
    """10 % and 50 % loss drop that fraction (binomial 4-sigma bounds) in each direction, the same for one seed;
    a cut drops everything; what passes arrives byte for byte."""
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    daemon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (ap, daemon):
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.0)
    try:
        outcomes = []
        for loss, seed in ((0.1, 1), (0.5, 1), (0.5, 1)):
            relay = UdpRelay(daemon.getsockname()[1], seed=seed)
            relay.autopilot_addr = ap.getsockname()
            relay.loss = loss
            n = 2000
            got_down, got_up = [], []
            for i in range(n):
                ap.sendto(b"down%05d" % i, relay.address)
                daemon.sendto(b"up%05d" % i, relay.daemon_side.getsockname())
                if i % 50 == 49:
                    relay.pump()
                    got_down += _drain(daemon)
                    got_up += _drain(ap)
            relay.pump()
            got_down += _drain(daemon)
            got_up += _drain(ap)
            sigma = math.sqrt(n * loss * (1 - loss))
            for got, dropped in ((got_down, relay.stats.down_dropped), (got_up, relay.stats.up_dropped)):
                assert abs(dropped - n * loss) < 4 * sigma, (loss, dropped)
                assert len(got) == n - dropped
            assert all(g.startswith(b"down") for g in got_down) and all(g.startswith(b"up") for g in got_up)
            outcomes.append((got_down, got_up))
            relay.cut = True
            ap.sendto(b"lost", relay.address)
            relay.pump()
            assert _drain(daemon) == [] and relay.stats.down_dropped > n * loss - 4 * sigma
            relay.close()
        assert outcomes[1] == outcomes[2]        # seeded: the same datagrams are lost
    finally:
        ap.close()
        daemon.close()


def _drain(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(65535))
        except (BlockingIOError, InterruptedError):
            return out


def test_relay_rewrites_a_message_and_keeps_its_sender(tmp_path):
    """A rewritten LOCAL_POSITION_NED keeps the autopilot's system/component ids and sequence and parses cleanly."""
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    daemon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (ap, daemon):
        s.bind(("127.0.0.1", 0))
    daemon.settimeout(2.0)
    relay = UdpRelay(daemon.getsockname()[1])
    relay.autopilot_addr = ap.getsockname()

    def shift(msg) -> bool:
        if msg.get_type() != "LOCAL_POSITION_NED":
            return False
        msg.x += 5.0
        return True

    relay.rewrite_down = shift
    try:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        mav.seq = 41
        ap.sendto(mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav),
                  relay.address)
        relay.pump()
        data = daemon.recv(65535)
        msg = mavlink.MAVLink(None).parse_buffer(data)[0]
        assert msg.get_type() == "LOCAL_POSITION_NED" and msg.x == pytest.approx(6.0) and msg.y == pytest.approx(2.0)
        assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()) == (1, 1, 41)
        assert relay.stats.rewritten == 1
    finally:
        relay.close()
        ap.close()
        daemon.close()


__all__ = ["INJECT_AFTER_S", "FaultedFlight", "SafeStateWatch", "UdpRelay", "assert_safe_end", "build_models",
           "fly_faulted", "load_parts", "mission_goal", "report", "small_config"]
