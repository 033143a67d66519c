"""frames.py: round trips (hypothesis), hand-computed known cases, quaternion normalisation."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavrl_deploy import frames

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
quat = st.tuples(*(st.floats(-1, 1, allow_nan=False) for _ in range(4))).filter(
    lambda q: np.linalg.norm(q) > 0.1).map(lambda q: frames.quat_normalize(np.array(q)))


@given(vec3)
def test_vector_round_trips(v):
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    np.testing.assert_allclose(frames.rates_frd_to_flu(frames.rates_flu_to_frd(v)), v)


@given(quat)
def test_quaternion_round_trip(q):
    back = frames.quat_frd_ned_to_flu_enu(frames.quat_flu_enu_to_frd_ned(q))
    # q and -q are the same rotation; quat_normalize picks w >= 0 except at w == 0.
    assert min(np.linalg.norm(back - q), np.linalg.norm(back + q)) < 1e-9


@given(quat, vec3)
def test_quaternion_conversion_agrees_with_vector_conversion(q_enu_flu, v_flu):
    """Rotating in ENU/FLU then converting == converting then rotating in NED/FRD."""
    v_enu = frames.quat_rotate(q_enu_flu, v_flu)
    q_ned_frd = frames.quat_flu_enu_to_frd_ned(q_enu_flu)
    v_ned = frames.quat_rotate(q_ned_frd, frames.flu_to_frd(v_flu))
    np.testing.assert_allclose(frames.enu_to_ned(v_enu), v_ned, atol=1e-9 * (1 + np.abs(v_flu).max()))


@given(quat)
def test_matrix_and_quaternion_agree(q):
    rot = frames.quat_to_matrix(q)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    back = frames.matrix_to_quat(rot)
    assert min(np.linalg.norm(back - q), np.linalg.norm(back + q)) < 1e-9


@given(st.tuples(*(st.floats(-10, 10, allow_nan=False) for _ in range(4))).filter(lambda q: np.linalg.norm(q) > 1e-3))
def test_normalisation_gives_unit_quaternion_with_nonnegative_w(q):
    n = frames.quat_normalize(np.array(q))
    assert abs(np.linalg.norm(n) - 1.0) < 1e-12
    assert n[0] >= 0.0


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 0]])
def test_normalisation_rejects_degenerate_quaternions(bad):
    with pytest.raises(ValueError, match="quaternion"):
        frames.quat_normalize(np.array(bad, dtype=float))


@given(angle)
def test_yaw_round_trip(yaw):
    back = frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(yaw))
    assert abs(frames.wrap_angle(back - yaw)) < 1e-9


@given(vec3, angle)
def test_heading_frame_round_trip(v, yaw):
    np.testing.assert_allclose(frames.heading_to_world(frames.world_to_heading(v, yaw), yaw), v, atol=1e-9)


# --- hand-computed cases --------------------------------------------------------------------

def test_facing_north_pitching_nose_down_both_conventions():
    """Facing north, 30 deg nose down. FRD/NED: yaw 0, pitch -30 deg; FLU/ENU: yaw +90 deg about z."""
    pitch = np.radians(30.0)
    q_ned_frd = frames.quat_from_euler_zyx(0.0, -pitch, 0.0)
    # NED/FRD: the nose (body x) points north and down (+z is down in NED).
    np.testing.assert_allclose(frames.quat_rotate(q_ned_frd, [1, 0, 0]), [np.cos(pitch), 0, np.sin(pitch)], atol=1e-12)
    q_enu_flu = frames.quat_frd_ned_to_flu_enu(q_ned_frd)
    # ENU/FLU: nose points north (+y) and down (-z); the left wing points west (-x).
    np.testing.assert_allclose(frames.quat_rotate(q_enu_flu, [1, 0, 0]), [0, np.cos(pitch), -np.sin(pitch)], atol=1e-12)
    np.testing.assert_allclose(frames.quat_rotate(q_enu_flu, [0, 1, 0]), [-1, 0, 0], atol=1e-12)
    assert frames.yaw_from_quat_enu_flu(q_enu_flu) == pytest.approx(np.pi / 2)
    assert frames.yaw_enu_to_ned(np.pi / 2) == pytest.approx(0.0)


def test_level_identity_cases():
    # A level drone facing east in ENU/FLU faces east in NED/FRD: heading 90 deg.
    q_ned = frames.quat_flu_enu_to_frd_ned(np.array([1.0, 0, 0, 0]))
    _, _, yaw_ned = frames.quat_to_euler_zyx(q_ned)
    assert yaw_ned == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


def test_positive_frd_roll_rate_is_positive_flu_roll_rate_and_yaw_flips():
    # + yaw rate in FRD (clockwise from above) is - yaw rate in FLU (counter-clockwise positive).
    np.testing.assert_allclose(frames.rates_frd_to_flu([0.5, 0.2, 0.3]), [0.5, -0.2, -0.3])


def test_heading_frame_hand_case():
    # Facing north (yaw 90 deg ENU): moving north is forward, moving east is to the right (-y).
    np.testing.assert_allclose(frames.world_to_heading([0, 2, 1], np.pi / 2), [2, 0, 1], atol=1e-12)
    np.testing.assert_allclose(frames.world_to_heading([3, 0, 0], np.pi / 2), [0, -3, 0], atol=1e-12)


def test_wrap_angle_range():
    assert frames.wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert frames.wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)


@given(st.lists(quat, min_size=2, max_size=2), vec3, angle)
def test_the_single_vector_paths_agree_with_the_batched_ones(qs, v, yaw):
    """One quaternion or vector takes a scalar path (the flight loop's hot case): same numbers as a batch of one."""
    q1, q2 = qs
    one = lambda f, *a: f(*(np.asarray(x)[None] for x in a))[0]  # noqa: E731 - the batched form of f(*a)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)  # noqa: E731
    raw = q1 * -3.0
    close(frames.quat_normalize(raw), one(frames.quat_normalize, raw))
    close(frames.quat_multiply(q1, q2), one(frames.quat_multiply, q1, q2))
    close(frames.quat_rotate(q1, v), one(frames.quat_rotate, q1, v))
    close(frames.quat_to_matrix(q1), one(frames.quat_to_matrix, q1))
    close(frames.yaw_from_quat_enu_flu(q1), one(frames.yaw_from_quat_enu_flu, q1))
    close(frames.enu_to_ned(v), one(frames.enu_to_ned, v))
    close(frames.flu_to_frd(v), one(frames.flu_to_frd, v))
    close(frames.world_to_heading(v, yaw), frames.world_to_heading(v[None], np.array([yaw]))[0])
    close(frames.heading_to_world(v, yaw), frames.heading_to_world(v[None], np.array([yaw]))[0])
    assert frames.quat_normalize(raw)[0] >= 0.0


@pytest.mark.parametrize("bad", [[0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0], [np.inf, 0.0, 0.0, 0.0]])
def test_a_single_degenerate_quaternion_is_refused_like_a_batch(bad):
    for q in (np.array(bad), np.array([bad])):
        with pytest.raises(ValueError, match="zero or not finite"):
            frames.quat_normalize(q)
