"""The arm and land sequences (mavrl_deploy/flight/commander.py) step by step against a link that records the
commands it is asked to send and answers them as the test says (the autopilot's answers are the input here)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.flight.commander import (
    ARM_RETRIES,
    ARM_RETRY_S,
    ARM_STREAM_S,
    LAND_RETRY_S,
    ArmSequence,
    ArmState,
    LandSequence,
    LandState,
)
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.records import FlightMode


@dataclass
class Answer:
    """A command in flight, answered by the test: result None = no COMMAND_ACK yet."""

    label: str
    result: int | None = None

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    def error(self) -> Exception | None:
        return None if self.result in (None, mavlink.MAV_RESULT_ACCEPTED) else RuntimeError(f"{self.label}: {self.result}")


class Dialect:
    companion_mode = "OFFBOARD"
    land_mode = "AUTO.LAND"

    def mode_params(self, mode_name: str) -> tuple[float, ...]:
        return (1.0, {"OFFBOARD": 6.0, "AUTO.LAND": 4.0}[mode_name], 0.0)


class CommandLink:
    dialect = Dialect()

    def __init__(self) -> None:
        self.sent: list[Answer] = []

    def send_command(self, command: int, params: tuple[float, ...] = (), label: str = "") -> Answer:
        self.sent.append(Answer(label))
        return self.sent[-1]


def telemetry(mode: str):
    return type("T", (), {"mode": FlightMode("px4", mode, 0), "pos_enu_m": np.array([1.0, 2.0, 3.0]),
                          "yaw_enu_rad": 0.5})()


def test_arm_streams_then_sets_the_mode_then_arms_and_retries_a_temporary_rejection():
    link, arm = CommandLink(), ArmSequence(start_s=0.0)
    assert arm.step(ARM_STREAM_S - 0.01, None, link) is None and link.sent == []       # setpoints only, first
    assert arm.step(ARM_STREAM_S, None, link) is None and link.sent[-1].label == "MAV_CMD_DO_SET_MODE(OFFBOARD)"
    link.sent[-1].result = mavlink.MAV_RESULT_ACCEPTED
    t = ARM_STREAM_S + 0.1
    assert arm.step(t, None, link) is None and link.sent[-1].label == "MAV_CMD_COMPONENT_ARM_DISARM(arm)"
    for attempt in range(1, ARM_RETRIES):
        link.sent[-1].result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert arm.step(t, None, link) is None and arm.state is ArmState.RETRY_WAIT
        n = len(link.sent)
        assert arm.step(t + ARM_RETRY_S - 0.01, None, link) is None and len(link.sent) == n      # not yet
        t += ARM_RETRY_S
        assert arm.step(t, None, link) is None and len(link.sent) == n + 1 and arm.attempts == attempt + 1
    link.sent[-1].result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED       # the last attempt: the refusal stands
    err = arm.step(t, None, link)
    assert err is not None and "ARM_DISARM" in err and arm.state is ArmState.FAILED
    assert arm.step(t + 1.0, None, link) == err and len(link.sent) == ARM_RETRIES + 1       # mode + 3 arms


def test_a_refused_mode_is_the_supervisors_command_error():
    link, arm = CommandLink(), ArmSequence(start_s=0.0)
    arm.step(ARM_STREAM_S, None, link)
    link.sent[-1].result = mavlink.MAV_RESULT_DENIED
    err = arm.step(ARM_STREAM_S + 0.1, None, link)
    assert err is not None and "DO_SET_MODE(OFFBOARD)" in err and len(link.sent) == 1      # never asked to arm


def test_land_holds_requests_and_a_refusal_is_logged_and_resent(caplog):
    link, land = CommandLink(), LandSequence()
    hold = land.step(0.0, telemetry("OFFBOARD"), link)
    assert hold is not None and np.allclose(hold.pos_enu_m, [1.0, 2.0, 3.0]) and hold.yaw_enu_rad == 0.5
    assert [a.label for a in link.sent] == ["MAV_CMD_DO_SET_MODE(AUTO.LAND)"] and land.state is LandState.SENT
    link.sent[-1].result = mavlink.MAV_RESULT_DENIED
    with caplog.at_level(logging.WARNING, logger="mavrl_deploy.flight.commander"):
        land.step(0.2, telemetry("OFFBOARD"), link)
    assert land.state is LandState.RETRY_WAIT and len(link.sent) == 1
    assert any("land request 1 failed" in r.getMessage() for r in caplog.records), caplog.text
    assert land.step(LAND_RETRY_S - 0.01, telemetry("OFFBOARD"), link) is not None and len(link.sent) == 1
    land.step(LAND_RETRY_S, telemetry("OFFBOARD"), link)
    assert len(link.sent) == 2 and land.attempts == 2
    link.sent[-1].result = mavlink.MAV_RESULT_ACCEPTED
    land.step(LAND_RETRY_S + 0.1, telemetry("OFFBOARD"), link)
    assert land.state is LandState.ACCEPTED
    assert land.step(LAND_RETRY_S + 0.2, telemetry("AUTO.LAND"), link) is None    # the autopilot lands: silence
    assert len(link.sent) == 2
