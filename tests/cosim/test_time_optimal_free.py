"""T_min over the free redundancy: the transcription against closed forms, and the paper's tests'
answer checked on its own resampled motion."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from cosim.core.errors import ConfigError
from cosim.paper.scenarios import paper_test
from cosim.paper.time_optimal import paper_test_min_time
from cosim.paper.time_optimal_free import (FreeTimeOptimalError, min_time_on_task, paper_test_free_solution,
                                           paper_test_min_time_free, topp_guess)
from plant_models import kinematics as K
from plant_models import params as P
from plant_models.paths.reach import start_posture
from plant_models.paths.trig import Circle

_XI = np.linspace(0.0, 1.0, 51)
PATH = Circle(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD)


def _identity(n: int) -> ca.Function:
    theta = ca.SX.sym("theta", n)
    return ca.Function("identity", [theta], [theta])


def _summed() -> ca.Function:
    """A 1-D task of two motors: their sum, a redundancy of one."""
    theta = ca.SX.sym("theta", 2)
    return ca.Function("summed", [theta], [theta[0] + theta[1]])


# The knot at xi = 0.2 is where the first case stops accelerating (v²/2a = 2 of 10): the switch
# falls on a knot, so the discrete optimum is the continuous one.
@pytest.mark.parametrize("length, v, a, expected", [
    (10.0, 2.0, 1.0, 2.0 / 1.0 + (10.0 - 2.0 ** 2 / 2.0) / 2.0),  # accelerate to v, cruise
    (1.0, 10.0, 2.0, np.sqrt(2.0 * 1.0 / 2.0)),                   # v never reached: s = a t^2 / 2
])
def test_one_motor_on_a_line_has_no_redundancy_and_takes_the_bang_bang_time(length, v, a, expected):
    line = length * _XI[:, None]
    sol = min_time_on_task(_identity(1), line, line, v, a, 100.0)
    assert sol.T_s == pytest.approx(expected, rel=1e-6)


def test_two_motors_sharing_a_task_move_it_with_their_summed_bounds():
    # along the guess only motor 0 moves (the fixed-path time: 6 s); free, both share the motion,
    # a line traversed at 2v and 2a: 4/2 + (10 - 4^2/4)/4 = 3.5 s
    target = 10.0 * _XI[:, None]
    guess = np.column_stack([10.0 * _XI, 0.0 * _XI])
    assert np.sum(topp_guess(guess, 2.0, 1.0)[1]) == pytest.approx(6.0, rel=2e-3)
    sol = min_time_on_task(_summed(), target, guess, 2.0, 1.0, 6.0)  # a split of 5 + 5 fits |θ| <= 6
    assert sol.T_s == pytest.approx(3.5, rel=1e-6)
    assert np.abs(sol.theta.sum(axis=1) - target[:, 0]).max() < 1e-8


def test_a_solve_that_does_not_converge_is_an_error_not_a_number():
    guess = np.column_stack([10.0 * _XI, 0.0 * _XI])  # 10 = θ0 + θ1 cannot be reached with |θ| <= 4
    with pytest.raises(FreeTimeOptimalError, match="expected a converged solve on 50 intervals"):
        min_time_on_task(_summed(), 10.0 * _XI[:, None], guess, 2.0, 1.0, 4.0)


def test_bad_bounds_and_shapes_are_rejected():
    line = _XI[:, None]
    with pytest.raises(ConfigError, match="v_max, a_max: expected positive finite bounds"):
        min_time_on_task(_identity(1), line, line, 0.0, 1.0, 10.0)
    with pytest.raises(ConfigError, match="theta_guess: expected a"):
        min_time_on_task(_identity(1), line, np.zeros(51), 1.0, 1.0, 10.0)
    with pytest.raises(ConfigError, match="targets: expected one row per knot"):
        min_time_on_task(_identity(1), line[:-1], line, 1.0, 1.0, 10.0)


def _distance_to_path_m(tip: np.ndarray, xi_lo: np.ndarray, xi_hi: np.ndarray) -> np.ndarray:
    """Each tip position's distance to P_d over the ξ interval it is in (a dense search there)."""
    grid = xi_lo[:, None] + (xi_hi - xi_lo)[:, None] * np.linspace(0.0, 1.0, 101)
    return np.min(np.linalg.norm(PATH.point(grid) - tip[:, None, :], axis=-1), axis=1)


@pytest.mark.parametrize("test", [6, 2])  # 10 rad/s, 10 rad/s² (tests 1, 4-7) and 100 (tests 2, 3)
def test_the_paper_tests_free_motion_is_faster_than_along_the_table_and_keeps_every_bound(test):
    setup = paper_test(test)
    v, a = setup.vel_bound_rad_s, setup.acc_bound_rad_s2
    sol = paper_test_free_solution(v, a)
    t_min_free = paper_test_min_time_free(v, a)
    assert t_min_free == sol.T_s and 0.0 < t_min_free <= paper_test_min_time(v, a)
    # the motion resampled on its own: 20 samples an interval, derivatives by finite differences
    t = np.linspace(0.0, sol.T_s, 20 * len(sol.h_s) + 1)
    theta, xi = sol.sample(t)
    dt = t[1] - t[0]
    assert np.all(np.abs(theta) <= np.asarray(P.THETA_MAX_RAD))
    assert np.abs(np.diff(theta, axis=0) / dt).max() <= v * (1 + 1e-6)
    assert np.abs(np.diff(theta, 2, axis=0) / dt ** 2).max() <= a * (1 + 1e-5)  # 1e-5: rounding of dt²
    assert np.array_equal(theta[0], start_posture(PATH)) and np.abs(sol.omega[0]).max() == 0.0
    # at the knots the tip is on the path to the start posture's IK tolerance (1e-9 m); between
    # them the constant-acceleration motion leaves it by its interpolation error, measured
    # 0.0044 mm at 10 rad/s: 0.01 mm, 1/50 of the smallest tracking error of Table II
    assert np.linalg.norm(K.tip_position_np(sol.theta) - PATH.point(sol.xi), axis=1).max() < 1e-8
    k = np.clip(np.searchsorted(sol.t_s, t, side="right") - 1, 0, len(sol.h_s) - 1)
    gap = _distance_to_path_m(K.tip_position_np(theta), sol.xi[k], sol.xi[k + 1])
    assert gap.max() < 1e-5
    assert xi[0] == 0.0 and xi[-1] == pytest.approx(1.0, abs=1e-12) and np.all(np.diff(xi) >= 0.0)
