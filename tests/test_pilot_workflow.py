"""The pilot workflow end to end over real UDP: the daemon (`[flight] start = "pilot"`) in lockstep against the sim
autopilot, a three-waypoint mission uploaded by MAVSDK's mission plugin on the ground-station link, and a scripted
pilot on that link (pymavlink: Position mode, arm, throttle up on MANUAL_CONTROL, the switch to OFFBOARD, a "go to"
addressed to the companion, the switch back). What the daemon sends is asserted where it arrives: the sim's
command_log of every mode, arm, take-off and land request with the link it came on. The restart test kills the
engaged daemon (or sends it SIGTERM) and starts another while the vehicle is in the air: what the new one sends is
recorded as it reaches the autopilot (SimAutopilot.on_message)."""

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav
from test_flight import build_models, load_parts, small_config

from mavrl_deploy.safety import Phase
from sim_bridge.px4.messages import lat_lon
from sim_bridge.px4.modes import MODE_LAND, MODE_LOITER, MODE_OFFBOARD, MODE_POSCTL

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SET_MODE, ARM = mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


@pytest.fixture(scope="session")
def pilot_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


def upload_with_mavsdk(sim, port: int, waypoints_enu_m) -> None:
    """MAVSDK's mission plugin uploads the waypoints while a thread paces the lockstep sim in real time."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission.mission import Mission, MissionItem, MissionPlan, MissionResult

    stop = threading.Event()

    def pace():
        while not stop.is_set():
            sim.autopilot.step(0.02)        # the autopilot alone: the camera renders nothing meanwhile
            time.sleep(0.02)

    thread = threading.Thread(target=pace, daemon=True)
    thread.start()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        items = []
        for e, n, u in waypoints_enu_m:
            lat, lon = lat_lon((e, n, 0.0))
            items.append(MissionItem(latitude_deg=lat * 1e-7, longitude_deg=lon * 1e-7, relative_altitude_m=u,
                                     speed_m_s=2.0, is_fly_through=True))
        assert Mission(system).upload_mission(MissionPlan(items)) == MissionResult.SUCCESS
    finally:
        sdk.destroy()
        stop.set()
        thread.join()


class ScriptedPilot:
    """The pilot at the ground station, one step per sim step (a fly_lockstep hook)."""

    def __init__(self, gcs_addr, wps, reposition_enu_m) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_addr[1]}", source_system=255,
                                               source_component=190, dialect="common")
        self.wps, self.reposition = wps, reposition_enu_m
        self.stage, self.t_stage = "wait", 0.0
        self.next_hb = 0.0
        self.texts: list[str] = []
        self.acks: list[tuple[int, int, int]] = []
        self.seen: list[tuple[float, str, Phase]] = []   # (sim t, the mode the daemon's link shows, the daemon's phase)
        self.marks: dict[str, float] = {}
        self.goals: tuple = ()                            # the daemon's goals when the pilot engaged it

    def _go(self, stage: str, t: float) -> None:
        self.stage, self.t_stage = stage, t
        self.marks[stage] = t

    def command(self, command, *p, component=1):
        p = list(p) + [0.0] * (7 - len(p))
        self.conn.mav.command_long_send(1, component, command, 0, *p)

    def keep_up(self, loop, t: float) -> None:
        """The ground station's heartbeat, what the companion told it, and what the daemon (when one runs) sees."""
        if t >= self.next_hb:
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.next_hb = t + 1.0
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191:
                self.texts.append(m.text.rstrip("\x00"))
            elif m.get_type() == "COMMAND_ACK" and m.get_srcComponent() == 191:
                self.acks.append((m.command, m.result, m.target_system))
        tm = None if loop is None else loop.link.telemetry
        if tm is not None:
            self.seen.append((t, tm.mode.name, loop.phase))

    def __call__(self, loop, sim, t: float) -> None:
        ap = sim.autopilot
        self.keep_up(loop, t)
        st = ap.state
        if self.stage == "wait" and t > 6.0:                       # the daemon idles in stand-by meanwhile
            assert loop.phase == Phase.STANDBY, loop.phase
            self.command(SET_MODE, 1, *MODE_POSCTL)
            self.command(ARM, 1)
            self._go("climb", t)
        elif self.stage == "climb":
            self.conn.mav.manual_control_send(1, 0, 0, 800, 0, 0)   # throttle up in Position mode
            if st.pos_enu_m[2] > 2.3:
                self._go("settle", t)
        elif self.stage == "settle":
            self.conn.mav.manual_control_send(1, 0, 0, 500, 0, 0)
            if t - self.t_stage > 1.5:
                self.command(SET_MODE, 1, *MODE_OFFBOARD)            # the pilot's switch: engage
                self.goals = loop.supervisor.goals                    # what the daemon read from the autopilot
                self._go("mission", t)
        elif self.stage == "mission":
            if loop.phase == Phase.STANDBY and ap.mode == MODE_LOITER:   # flown, held, handed back
                self.command(SET_MODE, 1, *MODE_OFFBOARD)
                self._go("second", t)
        elif self.stage == "second":
            if loop.phase == Phase.AVOID:        # engaged again (towards waypoint 1, behind): "go to" ahead
                lat, lon = lat_lon((self.reposition[0], self.reposition[1], 0.0))
                self.conn.mav.command_int_send(1, 191, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION,
                                               0, 0, -1, 1, 0, math.nan, lat, lon, self.reposition[2])
                self._go("reposition", t)
        elif self.stage == "reposition":
            if loop.phase in (Phase.GOAL_REACHED, Phase.HOVER):
                self.command(SET_MODE, 1, *MODE_POSCTL)              # the pilot takes it back
                self._go("switch", t)
        elif self.stage == "switch":
            self.conn.mav.manual_control_send(1, 0, 0, 500, 0, 0)
            if loop.phase == Phase.STANDBY and t - self.t_stage > 1.0:
                self._go("done", t)
                loop.request_abort("the test is over")
        if self.stage != "done" and t > 170.0:
            loop.request_abort(f"stuck in the pilot's stage {self.stage}")


def test_pilot_workflow_mavsdk_mission_engage_hand_back_reposition_and_release(pilot_models, empty_world, tmp_path):
    from mavrl_deploy.dryrun import fly_lockstep

    cfg = small_config()
    # The test's proportional actor overshoots a goal it turns towards: a looser tolerance than a drone's.
    cfg = dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, goal_tolerance_m=1.2))
    policy, mpc = load_parts(cfg, pilot_models["goal"])
    s = empty_world.start_enu_m
    # Ahead of the take-off heading (east): the test's proportional actor flies towards goals in front of it.
    wps = [(s[0] + 3.0, s[1], 2.5), (s[0] + 6.0, s[1] + 0.5, 3.0), (s[0] + 9.0, s[1], 2.5)]
    repo = (s[0] + 12.0, s[1], 2.5)
    mavsdk_port = free_udp_port()
    pilot: list[ScriptedPilot] = []

    def before(sim):
        upload_with_mavsdk(sim, mavsdk_port, wps)
        pilot.append(ScriptedPilot(sim.autopilot.gcs_listen_addr, wps, repo))

    f = fly_lockstep(cfg, empty_world, None, policy, mpc, tmp_path / "pilot.mcap", hooks=(lambda lp, sm, t: pilot[0](lp, sm, t),),
                     max_sim_s=200.0, settle_s=0.0, pilot_start=True, gcs_send_to=("127.0.0.1", mavsdk_port),
                     before_flight=before)
    p, ap, r = pilot[0], f.sim.autopilot, f.result
    codes = r.event_codes()
    (tmp_path / "events.txt").write_text("\n".join(str(e) for e in r.events))
    assert p.stage == "done", (p.stage, [str(e) for e in r.events], p.marks)
    assert f.sim.crash is None
    # The daemon never armed and never switched modes but to hand back, engaged: asserted where commands arrive.
    onboard = [(t, cmd) for t, link, _, comp, cmd, _ in ap.command_log if link == "onboard"]
    assert onboard and all(cmd == SET_MODE for _, cmd in onboard), onboard
    assert all(t > p.marks["mission"] for t, _ in onboard)
    assert not [e for e in ap.command_log if e[1] == "onboard" and e[4] == ARM]
    pilots = [(link, cmd) for _, link, sysid, _, cmd, _ in ap.command_log if sysid == 255]
    assert ("gcs", ARM) in pilots
    # The mission read from the autopilot, flown waypoint by waypoint, held, handed back; then a go-to.
    assert codes.count("engaged") == 2 and codes.count("waypoint_reached") >= 2, codes
    assert "handed_back" in codes and "new_goal" in codes
    new_goals = [e for e in r.events if e.code == "new_goal"]
    assert "mission of 3 waypoint(s)" in new_goals[0].reason and "go-to from system 255" in new_goals[-1].reason
    reached = [e for e in r.events if e.code == "goal_reached"]
    assert len(reached) == 2 and reached[-1].t_s > new_goals[-1].t_s
    np.testing.assert_allclose(f.loop.supervisor.goal_enu_m[:2], repo[:2], atol=0.05)
    # MAVSDK's three waypoints, as the daemon read them (each at its altitude above home), flown in order.
    home_up_m = ap.home_enu_m[2]
    np.testing.assert_allclose(np.array(p.goals), np.array(wps) + [0.0, 0.0, home_up_m], atol=0.05)
    t_wp, pos = r.trajectory_t_s, r.trajectory_pos_enu_m
    t_back = next(e.t_s for e in r.events if e.code == "handed_back")
    arrived = [float(t_wp[np.argmax(np.linalg.norm(pos[:, :2] - wp[:2], axis=1) < cfg.flight.goal_tolerance_m)])
               for wp in wps]
    assert p.marks["mission"] < arrived[0] < arrived[1] < arrived[2] < t_back, (arrived, t_back)
    up_m = [float(pos[np.searchsorted(t_wp, a), 2]) for a in arrived]
    np.testing.assert_allclose(up_m, [wp[2] + home_up_m for wp in wps], atol=0.25)     # 2.5 m, 3.0 m, 2.5 m
    assert (mav.MAV_CMD_DO_REPOSITION, mav.MAV_RESULT_ACCEPTED, 255) in p.acks
    # The operator was told, by STATUSTEXT through the autopilot's forwarding.
    for word in ("preflight_ok", "engaged", "waypoint_reached", "handed_back", "new_goal", "mode_changed"):
        assert any(word in text for text in p.texts), (word, p.texts)
    # A pilot's switch releases on the tick that first sees it (within one setpoint period).
    after = [(t, mode, phase) for t, mode, phase in p.seen if t > p.marks["switch"] and mode == "POSCTL"]
    assert after and after[0][2] == Phase.STANDBY, after[:3]


class DaemonKilled(BaseException):
    """The daemon's process killed between two ticks (SIGKILL, the watchdog): from here on it sends nothing."""


class RestartPilot(ScriptedPilot):
    """The pilot of the restart test. With the first daemon: take off in Position, engage, and 2 s into the avoidance
    the daemon is killed (`stop` "kill") or gets SIGTERM ("sigterm": it lands, and the pilot's switch to Position
    takes the vehicle back). With the second, started while the vehicle hovers in Position (the offboard-loss
    failsafe's, or the pilot's): a switch to OFFBOARD in the air, then land, take off again, engage, and take it
    back mid-avoidance."""

    def __init__(self, gcs_addr, stop: str) -> None:
        super().__init__(gcs_addr, [], None)
        self.stop = stop

    def __call__(self, loop, sim, t: float) -> None:
        ap = sim.autopilot
        self.keep_up(loop, t)
        stage, dt = self.stage, t - self.t_stage
        throttle = {"climb1": 800, "climb2": 800, "descend": 250}.get(stage, 500)
        self.conn.mav.manual_control_send(1, 0, 0, throttle, 0, 0)
        if stage in ("wait", "landed") and loop.phase == Phase.STANDBY and dt > 1.0:
            self.command(SET_MODE, 1, *MODE_POSCTL)
            self.command(ARM, 1)
            self._go("climb1" if stage == "wait" else "climb2", t)
        elif stage.startswith("climb") and ap.state.pos_enu_m[2] > 2.3:
            self._go("settle" + stage[-1], t)
        elif stage.startswith("settle") and dt > 1.5:
            self.command(SET_MODE, 1, *MODE_OFFBOARD)                 # the pilot's switch: engage
            self._go("engage" + stage[-1], t)
        elif stage == "engage1" and loop.phase == Phase.AVOID and dt > 2.0:
            self._go("stopped", t)
            if self.stop == "kill":
                raise DaemonKilled
            loop.request_abort("SIGTERM")                             # what `systemctl restart` sends
        elif stage == "stopped" and ap.mode == MODE_LAND:
            self.command(SET_MODE, 1, *MODE_POSCTL)                   # the pilot takes it back from the landing
            self._go("taken_back", t)
        elif stage == "restarted" and dt > 2.0:
            self.command(SET_MODE, 1, *MODE_OFFBOARD)                 # the pilot tries to hand it over in the air
            self._go("offboard_in_air", t)
        elif stage == "offboard_in_air" and dt > 1.0:
            self.marks["mode_before_landing"] = ap.mode
            self._go("descend", t)
        elif stage == "descend" and not ap.armed:                     # landed, disarmed by the autopilot
            self._go("landed", t)
        elif stage == "engage2" and loop.phase == Phase.AVOID and dt > 2.0:
            self.command(SET_MODE, 1, *MODE_POSCTL)                   # the pilot takes it back mid-avoidance
            self._go("switch", t)
        elif stage == "switch" and loop.phase == Phase.STANDBY and dt > 1.0:
            self._go("done", t)
            loop.request_abort("the test is over")
        if stage != "done" and t > 150.0:
            loop.request_abort(f"stuck in the pilot's stage {stage}")


@pytest.mark.parametrize("stop", ["kill", "sigterm"])
def test_a_daemon_restarted_mid_air_sends_nothing_until_the_pilot_lands_and_engages_again(stop, pilot_models,
                                                                                           empty_world, tmp_path):
    from test_fly_no_pilot import FORBIDDEN

    from mavrl_deploy.dryrun import fly_lockstep
    from sim_bridge.lockstep import LockstepSim

    cfg = small_config()
    policy, mpc = load_parts(cfg, pilot_models["goal"])
    s = empty_world.start_enu_m
    goal = (s[0] + 12.0, s[1], 2.5)
    sim = LockstepSim(cfg, empty_world, send_to=("127.0.0.1", free_udp_port()), gcs_listen=("127.0.0.1", 0),
                      gcs_send_to=("127.0.0.1", free_udp_port()))
    wire: list[tuple[float, str, int | None]] = []      # what reached the autopilot on the companion's link
    sim.autopilot.on_message = lambda t, link, m: wire.append((t, m.get_type(), getattr(m, "command", None))) \
        if link == "onboard" else None
    p = RestartPilot(sim.autopilot.gcs_listen_addr, stop)
    hooks = (lambda lp, sm, t: p(lp, sm, t),)
    first = dict(hooks=hooks, max_sim_s=60.0, settle_s=0.0, pilot_start=True, sim=sim)
    try:
        if stop == "kill":
            with pytest.raises(DaemonKilled):
                fly_lockstep(cfg, empty_world, goal, policy, mpc, tmp_path / "first.mcap", **first)
        else:                   # it lands on SIGTERM; released by the pilot's switch, it ends
            f1 = fly_lockstep(cfg, empty_world, goal, policy, mpc, tmp_path / "first.mcap", **first)
            assert p.stage == "taken_back" and f1.result.phase == Phase.ABORTED, [str(e) for e in f1.result.events]
        for _ in range(150):                                   # 3 s until the new daemon runs: nobody commands
            sim.step(0.02)
            p.keep_up(None, sim.time_s)
            p.conn.mav.manual_control_send(1, 0, 0, 500, 0, 0)
        ap = sim.autopilot
        assert ap.armed and ap.mode == MODE_POSCTL and ap.state.pos_enu_m[2] > 2.0    # Position (failsafe's/pilot's)
        p._go("restarted", sim.time_s)
        f = fly_lockstep(cfg, empty_world, goal, policy, mpc, tmp_path / "second.mcap", hooks=hooks, max_sim_s=150.0,
                         settle_s=0.0, pilot_start=True, sim=sim)
    finally:
        p.conn.close()
        sim.close()
    m, r = p.marks, f.result
    assert p.stage == "done", (p.stage, m, [str(e) for e in r.events])
    assert sim.crash is None
    second = [(t, kind, cmd) for t, kind, cmd in wire if t > m["restarted"]]
    flying = ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET")
    # In the air the new daemon sent no setpoint at all (so PX4 refused the pilot's OFFBOARD), nor any command.
    aloft = [w for w in second if w[0] < m["landed"]]
    assert aloft and not [w for w in aloft if w[1] in flying], sorted({w[1] for w in aloft})
    refused = [res for t, link, _, _, cmd, res in ap.command_log if link == "gcs" and cmd == SET_MODE
               and m["offboard_in_air"] - 0.1 < t < m["descend"]]
    assert refused and mav.MAV_RESULT_ACCEPTED not in refused and m["mode_before_landing"] == MODE_POSCTL
    # Landed and disarmed, its preflight passed: stand-by setpoints only (what PX4 needs to accept OFFBOARD), until
    # the pilot's engage after a new take-off.
    assert not [w for w in second if w[1] == "SET_ATTITUDE_TARGET" and w[0] < m["engage2"]]
    assert [w for w in second if w[1] == "SET_POSITION_TARGET_LOCAL_NED" and m["landed"] < w[0] < m["engage2"]]
    # No daemon ever armed, switched modes or took off: asserted where the commands arrive; the one exception is the
    # first daemon's landing on SIGTERM, before the restart.
    assert not [w for w in second if w[1] == "SET_MODE" or w[2] in FORBIDDEN]
    onboard = [(t, cmd) for t, link, _, _, cmd, _ in ap.command_log if link == "onboard"]
    if stop == "kill":
        assert onboard == []
    else:
        assert onboard and all(m["stopped"] <= t < m["taken_back"] and cmd == SET_MODE for t, cmd in onboard), onboard
    codes = r.event_codes()
    assert codes.count("engaged") == 1 and codes.index("preflight_failed") < codes.index("engaged")
    # It told the pilot why it stays out of this flight (STATUSTEXT, forwarded to the ground station).
    assert any("on_ground: landed_state IN_AIR" in e.reason and "already armed" in e.reason for e in r.events)
    assert "on_ground: landed_state IN_AIR" in "".join(p.texts), p.texts      # 50-character chunks, in order
    assert [e for e in r.events if e.code == "engaged"][0].t_s > m["engage2"]
    # Engaged, it flies: its attitude targets reach the autopilot and the vehicle closes on the goal.
    assert len([w for w in second if w[1] == "SET_ATTITUDE_TARGET" and m["engage2"] < w[0] < m["switch"]]) > 50
    t, pos = r.trajectory_t_s, r.trajectory_pos_enu_m
    gap = [float(np.linalg.norm(pos[np.searchsorted(t, m[k]), :2] - np.array(goal[:2]))) for k in ("engage2", "switch")]
    assert gap[1] < gap[0] - 1.0, gap
    # The pilot's switch released it on the tick that saw it: no attitude target reaches the autopilot after that.
    sight = next((t, phase) for t, mode, phase in p.seen if t > m["switch"] and mode == "POSCTL")
    assert sight[1] == Phase.STANDBY
    assert max(t for t, kind, _ in second if kind == "SET_ATTITUDE_TARGET") <= sight[0]
