"""estimator.py: hand-made telemetry sequences with known truth (constant velocity, constant acceleration,
noise, latency, EKF resets, out-of-order samples) and the attitude integration."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from mavrl_deploy import frames
from mavrl_deploy.config import EstimatorConfig
from mavrl_deploy.estimator import Estimator, EstimatorNotReady, integrate_attitude
from mavrl_deploy.mavlink.modes import UNKNOWN_MODE, LandedState
from mavrl_deploy.mavlink.telemetry import Telemetry

RATE_HZ = 50.0


def telemetry(t_s: float, pos, vel, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), reset_counter: int = 0,
              att_t_s: float | None = None) -> Telemetry:
    """A Telemetry snapshot as the MAVLink parser builds it, for hand-made sequences."""
    att_t = t_s if att_t_s is None else att_t_s
    return Telemetry(t_s=t_s, recv_t_s=t_s, stamp_boot_s=t_s, pos_t_s=t_s, att_t_s=att_t,
                     pos_enu_m=np.asarray(pos, float), vel_enu_m_s=np.asarray(vel, float),
                     q_enu_flu=np.asarray(q, float), rates_flu_rad_s=np.asarray(rates, float), armed=True,
                     mode=UNKNOWN_MODE, landed_state=LandedState.IN_AIR, system_status=4, battery_v=16.0,
                     battery_pct=90.0, home_valid=True, home_enu_m=np.zeros(3), autopilot="px4",
                     reset_counter=reset_counter)


def feed(est: Estimator, truth, t0: float, t1: float, noise=(0.0, 0.0), seed: int = 0) -> None:
    """truth(t) -> (pos, vel); samples at RATE_HZ with Gaussian noise (pos std, vel std)."""
    rng = np.random.default_rng(seed)
    for t in np.arange(t0, t1, 1.0 / RATE_HZ):
        pos, vel = truth(t)
        est.update(telemetry(t, pos + rng.normal(0, noise[0], 3), vel + rng.normal(0, noise[1], 3)))


def test_not_ready_before_samples():
    est = Estimator()
    assert not est.ready
    with pytest.raises(EstimatorNotReady, match="no telemetry yet"):
        est.state_at(0.0)


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_constant_velocity_is_tracked_and_predicted_exactly(model):
    est = Estimator(replace(EstimatorConfig(), model=model))
    v = np.array([2.0, -1.0, 0.5])
    p0 = np.array([10.0, 5.0, 2.0])
    feed(est, lambda t: (p0 + v * t, v), 0.0, 2.0)
    t_last = est.last_measurement_t_s
    s = est.state_at(t_last + 0.1)                   # command time, 100 ms ahead
    np.testing.assert_allclose(s.pos_enu_m, p0 + v * (t_last + 0.1), atol=1e-6)
    np.testing.assert_allclose(s.vel_enu_m_s, v, atol=1e-6)
    assert s.pos_age_s == pytest.approx(0.1) and not s.clamped
    past = est.state_at(1.234)                        # an image exposed in the past, between samples
    np.testing.assert_allclose(past.pos_enu_m, p0 + v * 1.234, atol=1e-6)
    lean = est.state_at(t_last + 0.1, covariance=False)      # the MPC's every-tick call: the state alone
    for name in ("pos_enu_m", "vel_enu_m_s", "accel_enu_m_s2", "q_enu_flu", "rates_flu_rad_s"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(s, name))
    assert np.all(np.isnan(lean.pos_std_m)) and np.all(np.isnan(lean.vel_std_m_s))
    assert np.all(s.pos_std_m > 0.0) and np.all(np.isfinite(s.vel_std_m_s))


def test_constant_acceleration_prediction_beats_cv():
    a = np.array([4.0, 0.0, -1.0])                    # the policy's act_max: 4 m/s^2 forward
    truth = lambda t: (0.5 * a * t * t, a * t)        # noqa: E731
    base = replace(EstimatorConfig(), vel_noise_m_s=0.02, pos_noise_m=0.02)
    ca, cv = Estimator(replace(base, model="ca", jerk_noise_m_s3=2.0)), Estimator(replace(base, model="cv"))
    for est in (ca, cv):
        feed(est, truth, 0.0, 2.0, noise=(0.02, 0.02), seed=3)
    t_cmd = ca.last_measurement_t_s + 0.1
    p_true, v_true = truth(t_cmd)
    s_ca, s_cv = ca.state_at(t_cmd), cv.state_at(t_cmd)
    err_ca = np.linalg.norm(s_ca.vel_enu_m_s - v_true)
    err_cv = np.linalg.norm(s_cv.vel_enu_m_s - v_true)
    assert err_ca < 0.3, f"CA velocity 100 ms ahead within 0.3 m/s, got {err_ca:.3f}"
    assert err_cv > 0.35, "CV cannot know the acceleration: ~a * 0.1 s = 0.4 m/s behind"
    assert abs(s_ca.accel_enu_m_s2[0] - 4.0) < 1.0 and np.all(s_cv.accel_enu_m_s2 == 0.0)
    assert np.linalg.norm(s_ca.pos_enu_m - p_true) < 0.05


def test_noise_is_smoothed():
    v = np.array([1.0, 1.0, 0.0])
    est = Estimator(replace(EstimatorConfig(), model="cv"))
    rng = np.random.default_rng(7)
    errs_raw, errs_est = [], []
    for t in np.arange(0.0, 4.0, 1.0 / RATE_HZ):
        meas = v + rng.normal(0, 0.2, 3)
        est.update(telemetry(t, v * t + rng.normal(0, 0.05, 3), meas))
        if t > 1.0:
            errs_raw.append(np.linalg.norm(meas - v))
            errs_est.append(np.linalg.norm(est.state_at(t).vel_enu_m_s - v))
    assert np.mean(errs_est) < 0.6 * np.mean(errs_raw)


def test_out_of_order_and_duplicate_samples_are_ignored():
    est = Estimator()
    est.update(telemetry(1.0, [0, 0, 0], [1, 0, 0]))
    est.update(telemetry(1.02, [0.02, 0, 0], [1, 0, 0]))
    before = est.state_at(1.02)
    assert not est.update_position(1.01, [5.0, 5.0, 5.0], [0, 0, 0])
    assert not est.update_position(1.02, [5.0, 5.0, 5.0], [0, 0, 0])
    assert est.rejected_out_of_order == 2
    np.testing.assert_allclose(est.state_at(1.02).pos_enu_m, before.pos_enu_m)
    assert not est.update_position(1.03, [np.nan, 0, 0])


def test_position_jump_restarts_instead_of_smoothing():
    est = Estimator()
    feed(est, lambda t: (np.array([1.0, 2.0, 3.0]), np.zeros(3)), 0.0, 1.0)
    est.update(telemetry(1.0, [11.0, 2.0, 3.0], [0, 0, 0]))        # an EKF reset moved the origin 10 m
    assert est.resets == 1
    np.testing.assert_allclose(est.state_at(1.0).pos_enu_m, [11.0, 2.0, 3.0], atol=1e-9)
    small = Estimator()
    feed(small, lambda t: (np.zeros(3), np.zeros(3)), 0.0, 1.0)
    small.update(telemetry(1.0, [0.3, 0.0, 0.0], [0, 0, 0]))      # within reset_jump_m: filtered
    assert small.resets == 0 and 0.0 < small.state_at(1.0).pos_enu_m[0] < 0.3


def test_reset_counter_change_restarts():
    est = Estimator()
    for i in range(20):
        est.update(telemetry(i * 0.02, [0, 0, 0], [0, 0, 0], reset_counter=5))
    est.update(telemetry(0.4, [0.5, 0.0, 0.0], [0, 0, 0], reset_counter=6))
    assert est.resets == 1
    np.testing.assert_allclose(est.state_at(0.4).pos_enu_m, [0.5, 0.0, 0.0])


def test_prediction_is_clamped_and_flagged():
    est = Estimator(replace(EstimatorConfig(), max_predict_s=0.2, model="cv"))
    feed(est, lambda t: (np.array([t, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])), 0.0, 1.0)
    t_last = est.last_measurement_t_s
    s = est.state_at(t_last + 5.0)
    assert s.clamped and s.pos_enu_m[0] == pytest.approx(t_last + 0.2)
    assert not est.state_at(t_last + 0.1).clamped
    assert est.state_at(t_last + 0.2).pos_std_m[0] > est.state_at(t_last).pos_std_m[0]


def test_history_answers_a_past_image_stamp():
    est = Estimator(replace(EstimatorConfig(), history_s=0.5, model="cv"))
    truth = lambda t: (np.array([math.sin(t), 0.0, 0.0]), np.array([math.cos(t), 0.0, 0.0]))   # noqa: E731
    feed(est, truth, 0.0, 3.0)
    t_img = est.last_measurement_t_s - 0.3            # 300 ms of camera latency
    np.testing.assert_allclose(est.state_at(t_img).pos_enu_m[0], math.sin(t_img), atol=2e-3)


def test_attitude_integration_by_body_rates():
    q0 = frames.quat_from_yaw_enu(0.3)
    q = integrate_attitude(q0, np.array([0.0, 0.0, 0.5]), 0.2)        # FLU yaw rate + = CCW: yaw grows
    assert frames.yaw_from_quat_enu_flu(q) == pytest.approx(0.4)
    rolled = integrate_attitude(np.array([1.0, 0, 0, 0]), np.array([1.0, 0.0, 0.0]), 0.1)
    assert frames.quat_to_euler_zyx(rolled)[0] == pytest.approx(0.1)
    # body rates act in the body frame: a yawed drone rolling still rolls about its own x axis
    qr = integrate_attitude(frames.quat_from_yaw_enu(math.pi / 2), np.array([0.2, 0.0, 0.0]), 1.0)
    roll, pitch, yaw = frames.quat_to_euler_zyx(qr)
    assert (roll, pitch, yaw) == pytest.approx((0.2, 0.0, math.pi / 2), abs=1e-9)


def test_attitude_at_command_time_uses_latest_rates():
    est = Estimator()
    for i in range(10):
        t = i * 0.02
        est.update(telemetry(t, [0, 0, 0], [0, 0, 0], q=frames.quat_from_yaw_enu(0.5 * t), rates=(0, 0, 0.5)))
    s = est.state_at(0.18 + 0.1)
    assert s.yaw_enu_rad == pytest.approx(0.5 * 0.28, abs=1e-9) and s.att_age_s == pytest.approx(0.1)
    np.testing.assert_allclose(s.rates_flu_rad_s, [0, 0, 0.5])


def _slow_clock_run(use_boot: bool) -> float:
    """An autopilot whose clock runs 10 % slow (PX4 SITL ran at 0.89x in the fixture): velocities are in
    its seconds. Returns the posterior's position error at the newest sample."""
    est = Estimator()
    v = np.array([0.0, 0.0, 5.0])
    tm = None
    for k in range(150):
        boot = k / 30.0
        t_flight = boot / 0.9
        tm = replace(telemetry(t_flight, v * boot, v), pos_boot_s=boot if use_boot else math.nan,
                     att_boot_s=boot if use_boot else math.nan)
        est.update(tm)
    return float(np.linalg.norm(est.state_at(tm.pos_t_s).pos_enu_m - tm.pos_enu_m))


def test_filter_runs_on_the_autopilot_clock():
    assert _slow_clock_run(use_boot=True) < 0.01
    assert _slow_clock_run(use_boot=False) > 0.05, "on our clock the reported velocity and dt disagree"


def test_autopilot_reboot_restarts_the_filter():
    est = Estimator()
    for k in range(30):
        est.update(replace(telemetry(100.0 + k * 0.02, [1.0, 0.0, 0.0], [0, 0, 0]), pos_boot_s=500.0 + k * 0.02))
    est.update(replace(telemetry(100.7, [0.0, 0.0, 0.0], [0, 0, 0]), pos_boot_s=0.5))     # boot clock restarted
    assert est.resets == 1 and est.last_measurement_t_s == pytest.approx(100.7)
    np.testing.assert_allclose(est.state_at(100.7).pos_enu_m, [0.0, 0.0, 0.0])


@pytest.mark.parametrize("model,dim", [("cv", 2), ("ca", 3)])
def test_process_model_matches_filterpy(model, dim):
    from filterpy.common import Q_discrete_white_noise

    cfg = replace(EstimatorConfig(), model=model)
    est = Estimator(cfg)
    var = (cfg.accel_noise_m_s2 if model == "cv" else cfg.jerk_noise_m_s3) ** 2
    for dt in (0.0, 0.013, 0.1, -0.05):
        np.testing.assert_allclose(est._q(dt), Q_discrete_white_noise(dim=dim, dt=abs(dt), var=var, block_size=3),
                                   rtol=1e-12, atol=1e-15)
    f = est._f(0.1)
    x = np.zeros(3 * dim)
    x[1] = 2.0                                                  # vx = 2 m/s
    if dim == 3:
        x[2] = 1.0                                              # ax = 1 m/s^2
    assert (f @ x)[0] == pytest.approx(0.2 + (0.005 if dim == 3 else 0.0))
