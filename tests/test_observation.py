"""x_t (paper Eq. 4) against hand-computed values: the signs of beta', chi', d_z and psi are pinned here."""

import math

import numpy as np
import pytest

from mavrl_deploy.observation import STATE_DIM, XT_FIELDS, compute_x_t, compute_x_t_from_world_velocity, heading_error_rad


def test_goal_due_north_drone_facing_east_flying_forward():
    # Goal at (0, 10, 3); the drone at (0, 0, 1) faces east (psi 0) and flies forward at 2 m/s, climbing.
    x = compute_x_t([0.0, 0.0, 1.0], [2.0, 0.0, 0.5], 0.0, [0.0, 10.0, 3.0])
    assert x.shape == (STATE_DIM,) and len(XT_FIELDS) == 7
    assert x[0] == pytest.approx(math.log(11.0))
    assert x[1] == pytest.approx(2.0)
    assert x[2] == pytest.approx(math.pi / 2)  # goal to the north = +90 deg from east, CCW
    assert x[3] == pytest.approx(2.0)  # goal above: d_z positive
    assert x[4] == pytest.approx(0.5)
    assert x[5] == pytest.approx(0.0)  # flying along the heading
    assert x[6] == pytest.approx(0.0)
    # Flying east while the goal is north: 90 deg off.
    assert heading_error_rad(x) == pytest.approx(math.pi / 2)


def test_sideways_flight_and_yaw_signs():
    # Facing north (psi = +pi/2), velocity to the LEFT in the heading frame = flying west in the world.
    x = compute_x_t([1.0, 1.0, 2.0], [0.0, 3.0, 0.0], math.pi / 2, [-2.0, 5.0, 1.0])
    assert x[0] == pytest.approx(math.log(5.0 + 1.0))  # d = (-3, 4): 5 m
    assert x[2] == pytest.approx(math.atan2(4.0, -3.0))
    assert x[3] == pytest.approx(-1.0)  # goal below
    assert x[5] == pytest.approx(math.pi / 2)  # velocity to the left = +90 deg
    assert x[6] == pytest.approx(math.pi / 2)
    # World velocity direction = chi' + psi = pi (west); goal direction atan2(4, -3) ~ 126.87 deg.
    assert heading_error_rad(x) == pytest.approx(math.pi - math.atan2(4.0, -3.0))


def test_world_velocity_variant_matches_and_yaw_wraps():
    # Facing north-west (psi = 3*pi/4 + 2*pi, must wrap), world velocity due north at 1 m/s.
    yaw = 3 * math.pi / 4 + 2 * math.pi
    x = compute_x_t_from_world_velocity([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], yaw, [1.0, 0.0, 0.0])
    assert x[6] == pytest.approx(3 * math.pi / 4)
    # North is 45 deg to the RIGHT of a north-west heading: chi' = -45 deg.
    assert x[5] == pytest.approx(-math.pi / 4)
    assert x[2] == pytest.approx(0.0)  # goal due east


def test_batched_shapes_and_bad_input():
    pos = np.zeros((5, 3))
    x = compute_x_t(pos, np.ones((5, 3)), np.zeros(5), np.full((5, 3), 2.0))
    assert x.shape == (5, 7)
    np.testing.assert_allclose(x[:, 0], np.log(np.sqrt(8.0) + 1.0))
    with pytest.raises(ValueError, match="end in 3"):
        compute_x_t(np.zeros(2), np.zeros(3), 0.0, np.zeros(3))
