"""A real PX4 SITL (SIH) session replayed through the telemetry parser, the estimator and the supervisor: EKF2's
in-flight heading reset (reset counter +1 after take-off, the position moved by ~7 cm) moves the goal and is
logged, but does not brake (safety.estimator_reset_brake_m)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from test_safety import GOAL, Harness

from mavrl_deploy.estimator import Estimator
from mavrl_deploy.mavlink.tlog import replay_tlog
from mavrl_deploy.records import Phase

TLOG = Path(__file__).resolve().parent / "fixtures" / "px4_sih_companion.tlog"


def test_px4_heading_reset_in_the_air_does_not_brake():
    est = Estimator()
    jumps, counters = [], []
    for _typ, tm, _parser in replay_tlog(TLOG):
        if tm is None:
            continue
        if not counters or counters[-1] != tm.reset_counter:
            counters.append(tm.reset_counter)
        est.update(tm)
        jump = est.pop_reset_jump()
        if jump is not None:
            jumps.append((jump, tm.landed_state))
    assert counters[-2:] == [13, 14], counters          # one reset in the session, after take-off
    assert len(jumps) == 1
    jump, landed = jumps[0]
    assert str(getattr(landed, "name", landed)) in ("IN_AIR", "2") and 0.01 < np.linalg.norm(jump) < 0.2, jumps
    # The supervisor flying the policy receives that frame shift.
    h = Harness()
    h.to_avoid()
    h.step()
    out = h.sup.step(replace(h.w.inputs(), frame_shift_enu_m=jump))
    assert out.phase == Phase.AVOID, [str(e) for e in h.sup.events]
    assert not any(e.code == "estimator_reset" and e.is_transition for e in h.sup.events)
    assert any(e.code == "estimator_reset" and "no brake" in e.reason for e in h.sup.events)
    np.testing.assert_allclose(h.sup.goal_enu_m, np.asarray(GOAL) + jump)
