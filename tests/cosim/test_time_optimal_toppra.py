"""Our time-optimal path parameterization against toppra's on the same sampled joint paths.

toppra (Pham & Pham's own implementation) interpolates the samples with a cubic spline where we
take second-order finite differences, and its forward pass shaves each ṡ² by 1e-4 to stay inside
the controllable sets; the acceleration bound is imposed at the grid points in both
(``Collocation``). Measured, the times agree to 4e-6 on the posture table (its time is set by the
roll motor's velocity bound, which both meet exactly) and to 5e-4 on the curved path with a free
end (5e-5 ending at rest): a relative tolerance of 2e-3 holds them with room, and still catches a
bound that is off by 1 % (on the table, the time moves with the velocity bound one for one).
"""

from __future__ import annotations

import numpy as np
import pytest
import toppra  # the dev extra pins it: a missing one is a failure, not a skip
import toppra.algorithm
import toppra.constraint

from cosim.paper.time_optimal import table_derivatives, time_optimal
from fmu_controller.mpc_build import posture_table
from plant_models import params as P
from plant_models.paths.trig import Circle

REL_TOL = 2e-3


def _limits(bound: float, n: int) -> np.ndarray:
    """toppra's (n, 2) lower and upper limits of a bound the n motors share."""
    return np.column_stack([-np.full(n, bound), np.full(n, bound)])


def _toppra_time(theta: np.ndarray, v: float, a: float, end_at_rest: bool) -> float:
    """toppra's fastest traversal of the samples ``theta`` (G, n) on a uniform grid over [0, 1], s.

    toppra asks for the end speed: a free end is the largest ṡ reachable at s = 1 from rest (the
    time-optimal profile is the pointwise largest feasible one, so it ends there)."""
    s = np.linspace(0.0, 1.0, theta.shape[0])
    n = theta.shape[1]
    constraints = [toppra.constraint.JointVelocityConstraint(_limits(v, n)),
                   toppra.constraint.JointAccelerationConstraint(
                       _limits(a, n), discretization_scheme=toppra.constraint.DiscretizationType.Collocation)]
    instance = toppra.algorithm.TOPPRA(constraints, toppra.SplineInterpolator(s, theta), gridpoints=s,
                                       parametrizer="ParametrizeConstAccel")
    sd_end = 0.0 if end_at_rest else float(np.sqrt(instance.compute_reachable_sets(0.0, 0.0)[-1, 1]))
    trajectory = instance.compute_trajectory(0.0, sd_end)
    assert trajectory is not None, "toppra found no parameterization"
    return float(trajectory.path_interval[1])


def _ours(theta: np.ndarray, v: float, a: float, end_at_rest: bool) -> float:
    return time_optimal(*table_derivatives(theta), v, a, end_at_rest=end_at_rest).T_s


def _curve() -> np.ndarray:
    s = np.linspace(0.0, 1.0, 801)
    return np.column_stack([3.0 * np.sin(2 * np.pi * s), 2.0 * np.cos(4 * np.pi * s) + 5.0 * s, 1.5 * s ** 2])


def _table() -> np.ndarray:
    return np.asarray(posture_table(Circle(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD)))


@pytest.mark.parametrize("end_at_rest", [False, True])
@pytest.mark.parametrize("theta, v, a", [
    (_curve(), 4.0, 6.0),      # velocity and acceleration bounds both active along the way
    (_curve(), 40.0, 5.0),     # acceleration-bound throughout
    (_table(), 10.0, 10.0),    # Table II tests 1, 4-7
    (_table(), 100.0, 100.0),  # Table II tests 2, 3
], ids=["curve-4-6", "curve-40-5", "table-10", "table-100"])
def test_the_time_agrees_with_toppra(theta, v, a, end_at_rest):
    assert _ours(theta, v, a, end_at_rest) == pytest.approx(_toppra_time(theta, v, a, end_at_rest), rel=REL_TOL)
