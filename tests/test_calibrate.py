"""mavrl_deploy/calibrate.py and `mavrl calibrate`: the hover-thrust fit recovers the sim drone's 0.5 from an MCAP log
of a flight of sim_bridge's quadrotor written through FlightLogWriter as the flight loop writes it; hand-computed
fits and lag; `check` finds each physical inconsistency with one line; `camera` reads a software RealSense and
checks / writes the [camera] table."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.calibrate import (
    CalibrationError,
    HoverSamples,
    check_config,
    fit_hover_thrust,
    hover_samples_from_log,
    lagged_command,
    update_toml_section,
)
from mavrl_deploy.cli import main
from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import SIM_CONFIG_PATH, load_config, load_sim_config
from mavrl_deploy.flightlog.writer import FlightLogWriter
from mavrl_deploy.frames import quat_to_euler_zyx, rates_flu_to_frd
from mavrl_deploy.mavlink.modes import LandedState, decode_mode
from mavrl_deploy.mavlink.telemetry import Telemetry
from mavrl_deploy.records import RateThrustCommand
from sim_bridge.quadrotor import Quadrotor

SETPOINT_HZ, TELEMETRY_HZ = 100, 50


def fly_sim_log(path: Path, duration_s: float = 20.0, excite: float = 0.12, seed: int = 0, vel_noise_m_s: float = 0.02,
                ground_s: float = 1.0) -> Path:
    """Fly the sim quadrotor (calibration/sim.toml: hover thrust 0.5) with an altitude hold whose feed-forward is
    wrong on purpose (0.46) plus thrust excitation, logging /setpoint and /telemetry like the flight loop."""
    cfg = load_sim_config()
    quad = Quadrotor(cfg.airframe, None, seed=seed, physics_rate_hz=cfg.sim.physics_rate_hz,
                     gust_std_m_s2=cfg.sim.gust_std_m_s2)
    quad.reset((0.0, 0.0, 3.0))
    clock = ManualClock(0.0)
    rng = np.random.default_rng(seed)
    mode = decode_mode("px4", 6 << 16)
    dt = 1.0 / SETPOINT_HZ
    with FlightLogWriter(path, clock, cfg.logging) as log:
        # A stretch on the ground first (landed, motors idle): the fit must leave it out.
        for _ in range(int(ground_s * TELEMETRY_HZ)):
            clock.advance(1.0 / TELEMETRY_HZ)
            log.log_setpoint(RateThrustCommand(np.zeros(3), 0.0, clock.now()))
            log.log_telemetry(_telemetry(clock.now(), np.array([0.0, 0.0, 0.0]), np.zeros(3), np.array([1.0, 0, 0, 0]),
                                         mode, LandedState.ON_GROUND))
        t0 = clock.now()
        for i in range(int(duration_s * SETPOINT_HZ)):
            t = clock.now()
            s = quad.state
            roll, pitch, _ = quat_to_euler_zyx(s.q_enu_flu)
            u = (0.46 + 0.08 * (3.0 - s.pos_enu_m[2]) - 0.10 * s.vel_enu_m_s[2]
                 + excite * math.sin(2 * math.pi * 0.7 * (t - t0)) + 0.5 * excite * math.sin(2 * math.pi * 1.9 * (t - t0)))
            rates_flu = np.array([-3.0 * roll, -3.0 * pitch, 0.0])
            cmd = RateThrustCommand(rates_flu_to_frd(rates_flu), float(u), t)
            log.log_setpoint(cmd)
            quad.step(cmd, dt)
            clock.advance(dt)
            if i % (SETPOINT_HZ // TELEMETRY_HZ) == 0:
                s = quad.state
                log.log_telemetry(_telemetry(clock.now(), s.pos_enu_m, s.vel_enu_m_s + rng.normal(0.0, vel_noise_m_s, 3),
                                             s.q_enu_flu, mode, LandedState.IN_AIR))
        assert quad.crash is None
    return path


def _telemetry(t, pos, vel, q, mode, landed):
    return Telemetry(t_s=t, recv_t_s=t + 0.004, stamp_boot_s=t + 10.0, pos_t_s=t, att_t_s=t, pos_enu_m=np.array(pos, float),
                     vel_enu_m_s=np.array(vel, float), q_enu_flu=np.array(q, float), rates_flu_rad_s=np.zeros(3), armed=True,
                     mode=mode, landed_state=landed, system_status=4, battery_v=15.8, battery_pct=80.0, home_valid=True,
                     home_enu_m=np.zeros(3), autopilot="px4")


def fly_mavlink_lockstep_log(path: Path, duration_s: float = 16.0, excite: float = 0.12) -> Path:
    """The sim autopilot (PX4-like, over real UDP) in lockstep, flown by MavlinkLink with rate + thrust setpoints:
    telemetry decoded by the link and logged with log_telemetry, setpoints with log_setpoint, as the flight loop
    does. OFFBOARD + arm after a second of setpoints, climb to 2 m, then thrust excitation around hover."""
    import dataclasses

    from mavrl_deploy.dryrun import LockstepClock, free_udp_port
    from mavrl_deploy.mavlink.link import MavlinkLink
    from sim_bridge.lockstep import LockstepSim

    cfg = load_sim_config()
    port = free_udp_port()
    sim = LockstepSim(cfg, None, camera=False, send_to=("127.0.0.1", port), seed=0)
    link = None
    try:
        clock = LockstepClock(sim)
        link = MavlinkLink(dataclasses.replace(cfg.mavlink, url=f"udpin:127.0.0.1:{port}"), clock)
        with FlightLogWriter(path, clock, cfg.logging) as log:
            link.wait_heartbeat(5.0)
            link.request_telemetry_streams(50.0)

            def idle():
                link.send_rate_thrust(RateThrustCommand(np.zeros(3), 0.0, clock.now()))

            def tick(thrust_fn):
                for tm in link.poll():
                    log.log_telemetry(tm)
                now = clock.now()
                tm = link.telemetry
                roll, pitch, _ = quat_to_euler_zyx(tm.q_enu_flu)
                cmd = RateThrustCommand(rates_flu_to_frd(np.array([-3.0 * roll, -3.0 * pitch, 0.0])),
                                        float(thrust_fn(tm, now)), now)
                link.send_rate_thrust(cmd)
                log.log_setpoint(cmd)
                clock.sleep_until(now + 1.0 / SETPOINT_HZ)

            for _ in range(SETPOINT_HZ):
                tick(lambda tm, now: 0.0)
            link.set_companion_mode(on_wait=idle)
            link.arm(on_wait=idle)
            t0 = clock.now()

            def thrust(tm, now):
                e = now - t0
                u = 0.46 + 0.08 * (min(2.0, 0.5 + 0.5 * e) - tm.pos_enu_m[2]) - 0.10 * tm.vel_enu_m_s[2]
                if e > 4.0:
                    u += excite * math.sin(2 * math.pi * 0.7 * e) + 0.5 * excite * math.sin(2 * math.pi * 1.9 * e)
                return u

            for _ in range(int((4.0 + duration_s) * SETPOINT_HZ)):
                tick(thrust)
        assert sim.crash is None and sim.state.pos_enu_m[2] > 1.0
    finally:
        if link is not None:
            link.close()
        sim.close()
    return path


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    return fly_sim_log(tmp_path_factory.mktemp("hover") / "flight.mcap")


def test_hover_thrust_recovered_from_sim_log(sim_log):
    samples = hover_samples_from_log(sim_log, 0.03)
    assert len(samples.t_s) > 900 and samples.t_s.min() > 1.0     # the ground stretch is out
    fit = fit_hover_thrust(samples)
    assert fit.model == "quadratic"                              # 0.3..0.7 thrust supports a curve
    assert fit.hover_thrust == pytest.approx(0.5, rel=0.02)      # acceptance: within 2 %
    # The sim's curve: T/W = u + 2 u^2 (hover 0.5, T/W 3): the fit sees it, T/W extrapolated from <= 0.7.
    assert fit.a == pytest.approx(1.0, abs=0.3) and fit.b == pytest.approx(2.0, abs=0.4)
    assert fit.thrust_to_weight == pytest.approx(3.0, rel=0.1)
    assert fit.residual_rms_m_s2 < 1.5


def test_hover_thrust_from_a_mavlink_lockstep_flight(tmp_path):
    """Acceptance through the dry-run path: telemetry as the sim autopilot sends it over MAVLink (50 Hz position,
    attitude, boot-clock stamps mapped by the link), commands as sent: hover 0.5 within 2 %."""
    log = fly_mavlink_lockstep_log(tmp_path / "lockstep.mcap")
    fit = fit_hover_thrust(hover_samples_from_log(log, load_sim_config().airframe.motor_time_constant_s))
    assert fit.hover_thrust == pytest.approx(0.5, rel=0.02)
    assert fit.model == "quadratic" and fit.thrust_to_weight == pytest.approx(3.0, rel=0.1)
    assert fit.n_samples > 600


def test_hover_thrust_cli_with_plot(sim_log, tmp_path, capsys):
    png = tmp_path / "fit.png"
    assert main(["calibrate", "hover-thrust", "--log", str(sim_log), "--plot", str(png), "--config", str(SIM_CONFIG_PATH)]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("hover_thrust="))
    assert float(line.split()[0].split("=")[1]) == pytest.approx(0.5, rel=0.02)
    assert "residual_rms_m_s2=" in line and "[airframe]" in out and "airframe.hover_thrust = 0.5" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_narrow_thrust_range_gives_a_linear_fit(tmp_path):
    log = fly_sim_log(tmp_path / "narrow.mcap", duration_s=12.0, excite=0.02, seed=1)
    fit = fit_hover_thrust(hover_samples_from_log(log, 0.03))
    assert fit.model == "linear" and fit.b == 0.0                # 0.46..0.54: no curvature claimed
    assert fit.hover_thrust == pytest.approx(0.5, rel=0.03)


def test_fit_on_exact_data_and_errors():
    u = np.linspace(0.2, 0.8, 200)
    vel = 0.3 * np.sin(np.arange(200))
    g = 9.80665
    for a, b in ((1.0, 2.0), (1.6, 0.4)):
        acc = g * (a * u + b * u * u) - 0.5 * vel - g     # level flight, drag 0.5 /s
        fit = fit_hover_thrust(HoverSamples(np.arange(200.0), u, acc, vel, np.ones(200)))
        hover = (-a + math.sqrt(a * a + 4 * b)) / (2 * b)
        assert fit.model == "quadratic" and fit.hover_thrust == pytest.approx(hover, rel=1e-6)
        assert fit.drag_z_per_s == pytest.approx(0.5, rel=1e-6) and fit.residual_rms_m_s2 < 1e-6
    flat = HoverSamples(np.arange(100.0), np.full(100, 0.5), np.zeros(100), np.zeros(100), np.ones(100))
    with pytest.raises(CalibrationError, match="hardly varies"):
        fit_hover_thrust(flat)
    with pytest.raises(CalibrationError, match="at least 50"):
        fit_hover_thrust(HoverSamples(*(np.ones(10) for _ in range(5))))


def test_lagged_command_hand_computed():
    t_cmd, u_cmd = np.array([0.0, 1.0]), np.array([0.0, 1.0])
    out = lagged_command(t_cmd, u_cmd, np.array([0.5, 1.0, 1.1, 1.3]), 0.1)
    np.testing.assert_allclose(out, [0.0, 0.0, 1 - math.exp(-1), 1 - math.exp(-3)])
    np.testing.assert_allclose(lagged_command(t_cmd, u_cmd, np.array([0.5, 1.2]), 0.0), [0.0, 1.0])


def test_log_without_rate_setpoints_is_a_clear_error(tmp_path):
    path = tmp_path / "empty.mcap"
    with FlightLogWriter(path, ManualClock(0.0)):
        pass
    with pytest.raises(CalibrationError, match="rate/thrust setpoints"):
        hover_samples_from_log(path)
    assert main(["calibrate", "hover-thrust", "--log", str(path)]) == 1


# --- check ---------------------------------------------------------------------------------------


def _keys(findings, level="error"):
    return {f.key for f in findings if f.level == level}


def test_check_shipped_files_have_no_errors():
    for name in ("sim.toml", "example-5inch.toml", "px4-sih.toml"):
        assert _keys(check_config(load_config(SIM_CONFIG_PATH.parent / name))) == set(), name


def test_check_flags_a_rate_limit_the_motors_cannot_swing():
    # PX4 SIH: 4 x 5 N motors on 0.2 m moment arms, 0.025 kg m^2: ~78 rad/s^2 at hover. MC_ROLLRATE_MAX's
    # 3.84 rad/s swung within the MPC's 70 ms rate model needs ~110: an error naming the largest that fits.
    cfg = load_config(SIM_CONFIG_PATH.parent / "px4-sih.toml")
    bad = replace(cfg, airframe=replace(cfg.airframe, max_rate_rad_s=3.84))
    found = [f for f in check_config(bad) if f.key == "airframe.max_rate_rad_s" and f.level == "error"]
    assert len(found) == 1 and "78 rad/s^2" in found[0].message and "at most 2.7" in found[0].message
    # A measured angular acceleration replaces the geometry's.
    fast = replace(bad, airframe=replace(bad.airframe, max_angular_accel_rad_s2=200.0))
    assert "airframe.max_rate_rad_s" not in _keys(check_config(fast))


@pytest.mark.parametrize("table,changes,key", [
    ("camera", {"fx_px": 700.0, "fy_px": 700.0}, "camera.fx_px"),           # 62 deg < 70 deg training view
    ("camera", {"height_px": 360, "cy_px": 180.0}, "camera.fy_px"),         # 46 deg vertical < 58 deg band
    ("camera", {"cx_px": 900.0}, "camera.cx_px"),
    ("camera", {"fps_hz": 6}, "camera.fps_hz"),
    ("airframe", {"thrust_to_weight": 1.25, "hover_thrust": 0.7}, "airframe.thrust_to_weight"),  # < 1/cos 40 deg
    ("airframe", {"hover_thrust": 0.9}, "airframe.hover_thrust"),           # no monotonic curve with T/W 3
    ("airframe", {"max_tilt_deg": 20.0}, "airframe.max_tilt_deg"),          # policy's 4 m/s^2 needs 22 deg
    ("airframe", {"max_yaw_rate_rad_s": 0.3}, "airframe.max_yaw_rate_rad_s"),
    ("mpc", {"min_thrust_norm": 0.5}, "mpc.min_thrust_norm"),
    ("flight", {"mission_altitude_m": 30.0}, "flight.mission_altitude_m"),
])
def test_check_finds_each_problem(table, changes, key):
    cfg = load_sim_config()
    bad = replace(cfg, **{table: replace(getattr(cfg, table), **changes)})
    assert key in _keys(check_config(bad))


def test_check_warns_on_inconsistent_curve_factor():
    cfg = load_sim_config()
    bad = replace(cfg, airframe=replace(cfg.airframe, thrust_curve_quadratic=0.2))
    f = check_config(bad)
    assert "airframe.thrust_curve_quadratic" in _keys(f, "warning") and not _keys(f)


def test_check_cli(tmp_path, capsys):
    assert main(["calibrate", "check", str(SIM_CONFIG_PATH)]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(SIM_CONFIG_PATH.read_text().replace("fx_px = 424.0", "fx_px = 700.0")
                   .replace("max_yaw_rate_rad_s = 2.0", "max_yaw_rate_rad_s = 0.3"))
    assert main(["calibrate", "check", str(bad)]) == 1
    lines = capsys.readouterr().out.splitlines()
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 2 and all(ln.startswith(str(bad)) for ln in errors)
    assert any("camera.fx_px" in ln and "70 deg" in ln for ln in errors)
    assert lines[-1].endswith("2 error(s), 1 warning(s)")   # fx != fy by > 5 %
    bad.write_text("[airframe]\nmass_kg = 'heavy'\n")
    assert main(["calibrate", "check", str(bad)]) == 1
    assert "error: schema:" in capsys.readouterr().out


# --- camera --------------------------------------------------------------------------------------


def test_update_toml_section_keeps_comments():
    text = "name = 'x'\n\n[camera]\nfx_px = 424.0   # focal\nmodel = \"d435i\"\n\n[mavlink]\nurl = 'a'\n"
    out = update_toml_section(text, "camera", {"fx_px": 421.5, "serial": "123"})
    assert "fx_px = 421.5   # focal" in out and 'serial = "123"\n\n[mavlink]' in out and "url = 'a'" in out
    assert update_toml_section("name = 'x'\n", "camera", {"fx_px": 1.0}).endswith("[camera]\nfx_px = 1.0\n")


def test_calibrate_camera_from_software_device(tmp_path, capsys):
    rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and libusb-1.0) not installed", exc_type=ImportError)
    from mavrl_deploy.commands.calibrate_cmd import camera_command
    from tests.test_realsense import INTR, SoftwareCamera

    assert rs is not None
    cam = SoftwareCamera(serial="f1234")
    cfg_path = tmp_path / "drone.toml"
    cfg_path.write_text(SIM_CONFIG_PATH.read_text())
    assert camera_command(None, str(cfg_path), False, find_devices=lambda: [cam.dev]) == 1   # 424 vs 421.75
    out = capsys.readouterr().out
    assert "camera.fx_px: file says 424.0, the device reports 421.75" in out
    assert camera_command("nope", str(cfg_path), False, find_devices=lambda: [cam.dev]) == 1
    assert "no RealSense with serial 'nope'" in capsys.readouterr().err
    assert camera_command(None, str(cfg_path), True, find_devices=lambda: [cam.dev]) == 0
    new = load_config(cfg_path)
    assert (new.camera.fx_px, new.camera.fy_px, new.camera.cx_px, new.camera.cy_px) == (
        INTR.fx_px, INTR.fy_px, INTR.cx_px, INTR.cy_px)
    assert new.camera.serial == "f1234" and new.airframe == load_sim_config().airframe
    assert "# The simulated drone" in cfg_path.read_text()                     # comments kept
    assert camera_command(None, str(cfg_path), False, find_devices=lambda: [cam.dev]) == 0
    assert "matches the device" in capsys.readouterr().out
    assert camera_command(None, None, False, find_devices=lambda: [cam.dev]) == 0   # no file: print the table
    assert "fx_px = 421.75" in capsys.readouterr().out


def test_attitude_controlled_runs_leave_out_position_control_and_idle_setpoints():
    from mavrl_deploy.calibrate import attitude_controlled

    # 0-1 s pre-arm zero thrust, 1-3 s position setpoints (take-off), 3-6 s attitude at 0.5, 6-7 s position
    # (a brake), 7-9 s attitude again, then nothing.
    t = np.arange(0.0, 9.0, 0.01)
    mpc = ~(((t >= 1.0) & (t < 3.0)) | ((t >= 6.0) & (t < 7.0)))
    thrust = np.where(t < 1.0, 0.0, 0.5)
    q = np.array([0.5, 2.0, 3.2, 3.6, 5.9, 6.2, 7.2, 7.6, 8.9, 9.5])
    keep = attitude_controlled(q, t, mpc, thrust, settle_s=0.5)
    assert keep.tolist() == [False, False, False, True, True, False, False, True, True, False]


def test_hover_fit_says_how_many_seconds_it_used(sim_log):
    fit = fit_hover_thrust(hover_samples_from_log(sim_log, 0.03))
    assert 10.0 < fit.seconds_used < 60.0
    assert f"seconds_used={fit.seconds_used:.1f}" in fit.describe()
