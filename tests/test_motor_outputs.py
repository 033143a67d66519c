"""Motor outputs from the autopilot (SERVO_OUTPUT_RAW, ACTUATOR_OUTPUT_STATUS) into telemetry, the log and the
report's saturation figure: the real PX4 bytes of the fixture tlog, and ACTUATOR_OUTPUT_STATUS as pymavlink packs it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PX4_TLOG

from mavrl_deploy.clock import ManualClock
from mavrl_deploy.flightlog.writer import FlightLogWriter
from mavrl_deploy.mavlink.parser import TelemetryParser
from mavrl_deploy.mavlink.tlog import replay_tlog
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.report.data import load_flight, motor_outputs
from mavrl_deploy.report.page import render, saturation_share

TLOG = PX4_TLOG


@pytest.fixture(scope="module")
def snapshots():
    return [tm for _mtype, tm, _p in replay_tlog(TLOG) if tm is not None]


def test_px4_servo_outputs_ride_along_in_telemetry(snapshots):
    flying = [tm for tm in snapshots if tm.armed and tm.servo_pwm_us and tm.pos_enu_m[2] > 1.0]
    assert len(flying) > 100
    pwm = np.array([tm.servo_pwm_us for tm in flying])
    assert pwm.shape[1] == 8
    assert np.all(pwm[:, :4] > 1000) and np.all(pwm[:, :4] < 2000)      # the quad's four motors, spinning
    assert np.all(pwm[:, 4:] == 900)                                      # the unused outputs at their disarmed value
    assert all(tm.servo_t_s <= tm.recv_t_s for tm in flying)
    first_armed = next(i for i, tm in enumerate(snapshots) if tm.armed)
    before = [tm for tm in snapshots[:first_armed] if tm.servo_pwm_us]
    # on the ground: the disarmed value, then PWM_MIN idle as PX4 arms (a heartbeat before it says armed)
    assert before and all(set(tm.servo_pwm_us) <= {900, 1000} for tm in before)
    assert set(before[0].servo_pwm_us) == {900}


def _decoded(msg):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.parse_buffer(msg.pack(mav))[0]


def test_actuator_output_status_pwm_is_read_and_other_values_refused():
    parser = TelemetryParser()
    values = [1500.0, 1620.0, 1480.0, 1990.0] + [0.0] * 28
    parser.handle(_decoded(mavlink.MAVLink_actuator_output_status_message(1_000_000, 4, values)), 10.0)
    tm = parser.snapshot()
    assert tm.servo_pwm_us == (1500, 1620, 1480, 1990) and tm.servo_t_s == 10.0
    normalised = [0.5, 0.6, 0.4, 0.99] + [0.0] * 28        # not PWM: not motor outputs we can read
    parser.handle(_decoded(mavlink.MAVLink_actuator_output_status_message(2_000_000, 4, normalised)), 11.0)
    assert parser.snapshot().servo_pwm_us == (1500, 1620, 1480, 1990) and parser.stats.invalid_values == 1


def test_motor_channels_and_saturation_share():
    rows = [(0.0, [1500.0, 1500.0, 900.0]), (0.1, [2000.0, 1400.0, 900.0]), (0.2, [1960.0, 1100.0, 900.0]),
            (0.3, [1200.0, 1300.0, 900.0])]
    m = motor_outputs(rows)
    np.testing.assert_allclose(m.values, [[0.5, 0.5], [1.0, 0.4], [0.96, 0.1], [0.2, 0.3]])   # channel 3 never a motor
    assert saturation_share(m) == pytest.approx(0.5)
    assert len(motor_outputs([(0.0, [900.0, 900.0])])) == 0 and len(motor_outputs([])) == 0


def test_report_of_a_px4_log_shows_motor_saturation(snapshots, tmp_path):
    """The fixture's telemetry through the real log writer, then the report: the motor panel and its share."""
    clock = ManualClock(0.0)
    path = tmp_path / "px4.mcap"
    with FlightLogWriter(path, clock, threaded=False) as w:
        for tm in snapshots:
            clock.sleep_until(tm.recv_t_s)
            w.log_telemetry(tm)
    d = load_flight(path)
    assert d.autopilot == "px4" and d.motor_outputs.values.shape[1] == 4
    assert len(d.motor_outputs) == len({tm.servo_t_s for tm in snapshots if tm.armed and math.isfinite(tm.servo_t_s)})
    page, _ = render(d)
    assert "Motor outputs while armed, as the autopilot reported them (4 motors" in page
