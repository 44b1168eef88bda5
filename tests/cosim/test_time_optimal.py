"""The time-optimal path parameterization against answers known in closed form, and T_min of the
paper's tests."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.core.errors import ConfigError
from cosim.paper.scenarios import paper_test
from cosim.paper.time_optimal import paper_test_min_time, table_derivatives, time_optimal


def _line(length: float, points: int = 401):
    s = np.linspace(0.0, 1.0, points)
    return s, np.full((points, 1), length), np.zeros((points, 1))


@pytest.mark.parametrize("length, v, a, end_at_rest, expected", [
    (10.0, 2.0, 1.0, False, 2.0 / 1.0 + (10.0 - 2.0 ** 2 / 2.0) / 2.0),  # accelerate to v, cruise
    (10.0, 2.0, 1.0, True, 10.0 / 2.0 + 2.0 / 1.0),                    # ... and brake to rest
    (1.0, 10.0, 2.0, False, np.sqrt(2.0 * 1.0 / 2.0)),                 # v never reached: s = a t^2 / 2
    (1.0, 10.0, 2.0, True, 2.0 * np.sqrt(1.0 / 2.0)),                  # bang-bang
])
def test_a_straight_line_takes_the_bang_bang_time(length, v, a, end_at_rest, expected):
    assert time_optimal(*_line(length), v, a, end_at_rest=end_at_rest).T_s == pytest.approx(expected, rel=2e-3)


def test_the_profile_keeps_every_motor_inside_its_bounds_on_a_curved_path():
    s = np.linspace(0.0, 1.0, 801)
    theta = np.column_stack([3.0 * np.sin(2 * np.pi * s), 2.0 * np.cos(4 * np.pi * s) + 5.0 * s])
    _, dq, ddq = table_derivatives(theta)
    v, a = np.array([4.0, 6.0]), np.array([8.0, 5.0])
    prof = time_optimal(s, dq, ddq, v, a)
    sdot = np.sqrt(prof.x)
    assert np.all(np.abs(dq * sdot[:, None]) <= v * (1 + 1e-6))
    acc = ddq[:-1] * prof.x[:-1, None] + dq[:-1] * prof.u[:, None]
    assert np.all(np.abs(acc) <= a * (1 + 1e-6))
    # optimal: at every grid point some bound is active or the speed is at its velocity limit
    assert np.mean(np.isclose(np.max(np.abs(acc) / a, axis=1), 1.0, atol=1e-3) |
                   np.isclose(np.max(np.abs(dq[:-1] * sdot[:-1, None]) / v, axis=1), 1.0, atol=1e-3)) > 0.95
    slower = time_optimal(s, dq, ddq, v / 2, a)
    assert slower.T_s > prof.T_s


def test_t_min_of_the_paper_tests_follows_the_roll_bound():
    t6, t2 = paper_test(6), paper_test(2)
    tmin6 = paper_test_min_time(t6.vel_bound_rad_s, t6.acc_bound_rad_s2)
    # the roll needs ~16 rad/s at s = 1 over T = 15 s: at 10 rad/s the path takes at least ~24 s
    assert 22.0 < tmin6 < 27.0 and tmin6 > t6.T_act_s
    assert paper_test_min_time(t2.vel_bound_rad_s, t2.acc_bound_rad_s2) < tmin6 / 5  # 100 rad/s: far faster


def test_bad_bounds_and_shapes_are_rejected():
    with pytest.raises(ConfigError, match="v_max, a_max: expected positive finite bounds"):
        time_optimal(*_line(1.0), 0.0, 1.0)
    with pytest.raises(ConfigError, match="expected an increasing grid"):
        time_optimal(np.array([0.0, 0.0]), np.ones((2, 1)), np.zeros((2, 1)), 1.0, 1.0)
