"""`mavrl fly`'s outcome line and exit status from the supervisor's events (mavrl_deploy/outcome.py)."""

from __future__ import annotations

import subprocess
import sys

from mavrl_deploy.config import PACKAGE_ROOT
from mavrl_deploy.outcome import EXIT_ABORTED, EXIT_ARRIVED, EXIT_RELEASED, EXIT_SIGNAL, classify
from mavrl_deploy.records import Phase, SupervisorEvent


def ev(t, a, b, code, reason=""):
    return SupervisorEvent(t, Phase(a), Phase(b), code, reason or code)


TAKEOFF = [ev(0.0, "preflight", "arm", "preflight_ok"), ev(2.0, "arm", "takeoff", "armed"),
           ev(4.0, "takeoff", "avoid", "takeoff_done")]
LANDING = [ev(30.0, "land", "done", "landed", "landed and disarmed (ON_GROUND)")]


def test_arrival_even_after_a_brake_it_recovered_from():
    events = TAKEOFF + [ev(6.0, "avoid", "brake", "estimator_reset"), ev(7.0, "brake", "avoid", "recovered"),
                        ev(20.0, "avoid", "goal_reached", "goal_reached", "0.7 m from the goal"),
                        ev(21.0, "goal_reached", "hover", "stopped"), ev(23.0, "hover", "land", "hover_done")] + LANDING
    out = classify(Phase.DONE, events)
    assert (out.kind, out.exit_code) == ("arrived", EXIT_ARRIVED)
    assert out.line() == "mavrl fly: outcome arrived: 0.7 m from the goal"


def test_failsafe_landing_is_an_abort_naming_its_cause():
    events = TAKEOFF + [ev(6.0, "avoid", "brake", "depth_stale"), ev(7.0, "brake", "avoid", "recovered"),
                        ev(9.0, "avoid", "land", "geofence", "altitude 0.2 m below the 0.3 m floor")] + LANDING
    out = classify(Phase.DONE, events)
    assert (out.kind, out.code, out.exit_code) == ("aborted", "geofence", EXIT_ABORTED)
    assert out.line() == "mavrl fly: outcome aborted (geofence): altitude 0.2 m below the 0.3 m floor"
    # never took off
    out = classify(Phase.ABORTED, [ev(30.0, "preflight", "aborted", "preflight_timeout", "no GPS fix")])
    assert (out.kind, out.code, out.exit_code) == ("aborted", "preflight_timeout", EXIT_ABORTED)


def test_release_to_the_pilot():
    events = TAKEOFF + [ev(8.0, "avoid", "released", "mode_changed", "the pilot switched to POSCTL")]
    out = classify(Phase.RELEASED, events)
    assert (out.kind, out.code, out.exit_code) == ("released", "mode_changed", EXIT_RELEASED)
    assert "released to the pilot (mode_changed)" in out.line()


def test_signal_landing_and_signal_on_the_ground():
    events = TAKEOFF + [ev(8.0, "avoid", "land", "abort_requested", "SIGTERM: landing")] + LANDING
    out = classify(Phase.DONE, events)
    assert (out.kind, out.exit_code) == ("signal", EXIT_SIGNAL)
    assert out.line() == "mavrl fly: outcome landed by signal: SIGTERM: landing"
    out = classify(Phase.ABORTED, [ev(1.0, "arm", "aborted", "abort_requested", "SIGINT while arming")])
    assert out.exit_code == EXIT_SIGNAL
    # an abort requested by something else (a flight-time limit) is an abort
    events = TAKEOFF + [ev(9.0, "avoid", "land", "abort_requested", "flight exceeded 9 s: landing")] + LANDING
    assert classify(Phase.DONE, events).exit_code == EXIT_ABORTED


def test_the_codes_are_distinct_and_in_the_help():
    assert len({EXIT_ARRIVED, EXIT_ABORTED, EXIT_SIGNAL, EXIT_RELEASED, 1}) == 5
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "fly", "--help"], capture_output=True, text=True,
                       cwd=PACKAGE_ROOT, timeout=60)
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    for phrase in ("0 arrived", "2 aborted by a failsafe", "3 landed by SIGTERM/SIGINT", "4 released to the pilot"):
        assert phrase in text, text
