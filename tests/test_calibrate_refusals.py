"""`mavrl calibrate hover-thrust` prints [airframe] values only from a fit a flying drone can have: hover thrust
inside (0, 1), thrust-to-weight at least 1, drag that opposes the velocity, values the schema accepts. Anything
else is exit 1 with the reason. --plot never writes over the log and needs an image name."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.calibrate import HoverFit, fit_hover_thrust, fit_problems, hover_samples_from_log
from mavrl_deploy.cli import main
from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import LoggingConfig
from mavrl_deploy.flightlog.writer import FlightLogWriter
from mavrl_deploy.mavlink.modes import decode_mode
from mavrl_deploy.records import LandedState, RateThrustCommand, Telemetry

G = 9.80665


def hover_log(path: Path, a: float, b: float, drag_per_s: float, u_mid: float = 0.5, u_amp: float = 0.2,
              seconds: float = 20.0) -> Path:
    """A level airborne flight at 50 Hz whose vertical acceleration is g (a u + b u^2 - 1) - drag vz, logged as the
    daemon logs it (/setpoint thrust, /telemetry), the thrust swept over u_mid +- u_amp."""
    clock = ManualClock(100.0)
    w = FlightLogWriter(path, clock, LoggingConfig(chunk_size_kb=64), threaded=False)
    vz, z = 0.0, 5.0
    for _ in range(int(seconds * 50)):
        clock.advance(0.02)
        t = clock.now()
        u = u_mid + u_amp * math.sin(2.0 * math.pi * 0.3 * t) * math.sin(2.0 * math.pi * 0.05 * t + 0.3)
        acc = G * (a * u + b * u * u - 1.0) - drag_per_s * vz
        vz += acc * 0.02
        z += vz * 0.02
        w.log_setpoint(RateThrustCommand(np.zeros(3), u, t))
        w.log_telemetry(Telemetry(
            t_s=t, recv_t_s=t, stamp_boot_s=t, pos_t_s=t, att_t_s=t, pos_enu_m=np.array([0.0, 0.0, z]),
            vel_enu_m_s=np.array([0.0, 0.0, vz]), q_enu_flu=np.array([1.0, 0.0, 0.0, 0.0]), rates_flu_rad_s=np.zeros(3),
            armed=True, mode=decode_mode("px4", 6 << 16), landed_state=LandedState.IN_AIR, system_status=4,
            battery_v=15.8, battery_pct=80.0, home_valid=True, home_enu_m=np.zeros(3), autopilot="px4"))
    w.close()
    return path


@pytest.mark.parametrize("name, a, b, drag, u_mid, u_amp, seconds, needles", [
    # too weak: T/W(u) = 0.877 u hovers at 1.14 (linear thrust, no curvature)
    ("weak", 0.877, 0.0, 0.4, 0.62, 0.2, 20.0, ["hover_thrust = 1.14", "outside (0, 1)", "below 1"]),
    # too weak with a curve: T/W(1) = 0.88
    ("weak-curve", 0.3, 0.58, 0.4, 0.62, 0.3, 20.0, ["thrust_to_weight = 0.8", "below 1", "outside (0, 1)"]),
    # drag that pushes along the velocity (a log whose velocity and thrust disagree)
    ("pushing-drag", 2.0, 0.0, -0.5, 0.5, 0.2, 8.0, ["drag_z_per_s = -0.", "negative"]),
    # a concave thrust curve: PX4's THR_MDL_FAC (k) below 0, which the schema refuses
    ("concave", 2.6, -0.6, 0.4, 0.5, 0.3, 20.0, ["thrust_curve_quadratic = -0.3", "out of range; expected [0.0, 1.0]"]),
])
def test_impossible_fit_is_refused(tmp_path, capsys, name, a, b, drag, u_mid, u_amp, seconds, needles):
    log = hover_log(tmp_path / f"{name}.mcap", a, b, drag, u_mid=u_mid, u_amp=u_amp, seconds=seconds)
    assert main(["calibrate", "hover-thrust", "--log", str(log)]) == 1
    out, err = capsys.readouterr()
    assert "hover_thrust=" in out and "[airframe]" not in out, out   # the fit is shown, no values to copy
    assert "impossible fit" in err and str(log) in err, err
    for needle in needles:
        assert needle in err, (needle, err)


def test_a_possible_fit_still_prints_its_values(tmp_path, capsys):
    log = hover_log(tmp_path / "good.mcap", 1.0, 2.0, 0.4, u_amp=0.25)     # the sim drone: hover 0.5, T/W 3
    assert main(["calibrate", "hover-thrust", "--log", str(log)]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "[airframe]" in out and "hover_thrust = 0.49" in out


def test_fit_problems_hand_made():
    ok = HoverFit(0.5, "quadratic", 1.0, 2.0, 0.5, 3.0, 2 / 3, 0.1, 500, (0.3, 0.7), 10.0)
    assert fit_problems(ok) == []
    from dataclasses import replace

    assert "outside (0, 1)" in fit_problems(replace(ok, hover_thrust=1.14))[0]
    assert "outside (0, 1)" in fit_problems(replace(ok, hover_thrust=math.nan))[0]
    assert "below 1" in fit_problems(replace(ok, thrust_to_weight=0.88))[0]
    assert "negative" in fit_problems(replace(ok, drag_z_per_s=-0.5))[0]
    assert fit_problems(replace(ok, drag_z_per_s=-0.01)) == []          # noise around zero drag is not refused
    assert "hover_thrust = 0.97 is out of range" in fit_problems(replace(ok, hover_thrust=0.97))[0]   # schema <= 0.95


@pytest.mark.parametrize("plot, needle", [("LOG", "is the flight log being read"), ("fit.mcap", "ending in .png"),
                                          ("nodir/fit.png", "does not exist")])
def test_plot_path_is_checked_before_the_fit(tmp_path, capsys, plot, needle):
    log = hover_log(tmp_path / "good.mcap", 1.0, 2.0, 0.4, u_amp=0.25, seconds=8.0)
    before = log.read_bytes()
    plot = str(log) if plot == "LOG" else str(tmp_path / plot)
    assert main(["calibrate", "hover-thrust", "--log", str(log), "--plot", plot]) == 1
    err = capsys.readouterr().err
    assert needle in err and "--plot" in err, err
    assert log.read_bytes() == before


def test_synthetic_log_recovers_its_own_curve(tmp_path):
    """The generator above is what the fit reads: a possible drone comes back as itself."""
    fit = fit_hover_thrust(hover_samples_from_log(hover_log(tmp_path / "g.mcap", 1.0, 2.0, 0.4, u_amp=0.25)))
    assert fit.model == "quadratic" and fit.hover_thrust == pytest.approx(0.5, abs=0.01)
    assert 0.2 < fit.drag_z_per_s < 0.8        # the log's thrust has no motor lag; the fit assumes 30 ms


def test_curve_factor_noise_around_a_bound_is_reported_at_the_bound():
    from dataclasses import replace

    from mavrl_deploy.calibrate import airframe_values

    ok = HoverFit(0.5, "quadratic", 2.0, 0.0, 0.5, 2.0, 0.0, 0.1, 500, (0.3, 0.7), 4.0)
    assert airframe_values(replace(ok, thrust_curve_quadratic=-0.029))["thrust_curve_quadratic"] == 0.0
    assert fit_problems(replace(ok, thrust_curve_quadratic=-0.029)) == []
    assert fit_problems(replace(ok, thrust_curve_quadratic=-0.3))      # not noise: refused
