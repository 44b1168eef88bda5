"""plant_models/posture_search.py and the posture table along paths the tool can follow.

The property: a path made from the forward kinematics of a smooth motor trajectory inside the
motor bounds is reachable, so the posture table along it must be found, wherever its file starts.

Reachable by construction, and checked so: a file path (polyline, waypoints) is the tips of 40
postures of a smooth trajectory; between them the path is a rounded chord or a spline, not the
trajectory's tips, so the generator also certifies every grid point of the posture table: plain
Newton steps (minimum-norm, no bounds, no posture pull: not the search under test), chained along
the grid from the trajectory's posture nearest the first point, must put the tip on it inside 95 %
of every motor bound (where the search may go). An ellipse is drawn about the tip of a random
posture at which the tip can move every way (semi-axes 1-5 mm; a random heading, tilt and sense:
it starts at the end of its horizontal axis, a random point about the centre) and certified the
same way from that posture. A drawn path whose certificate fails is drawn
again; the test counts those and requires them rare, so the generator does not filter the paths
down to the ones that are easy.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from plant_models import kinematics as K
from plant_models import params as P
from plant_models.paths import reach
from plant_models.paths.errors import PathError, PathReachError
from plant_models.paths.spec import PathSpec, build_path
from plant_models.paths.trig import Ellipse
from plant_models.posture_search import MAX_STARTS, TOOL_LENGTH_M, reach_posture, turned_roll

BOUNDS = np.asarray(P.THETA_MAX_RAD)
GRID = np.linspace(0.0, 1.0, reach.POSTURE_TABLE_POINTS)
PATHS_PER_SHAPE = 50


def _newton(target: np.ndarray, theta: np.ndarray, steps: int = 30) -> np.ndarray | None:
    """Minimum-norm Newton steps toward ``target`` from ``theta``; None unless it lands within 1e-10 m."""
    for _ in range(steps):
        tip, jac = K.tip_and_jacobian_np(theta)
        err = target - tip
        if not np.all(np.isfinite(err)):  # a bend past asin's domain: not a posture
            return None
        if np.linalg.norm(err) < 1e-10:
            return theta
        theta = theta + np.linalg.lstsq(jac, err, rcond=None)[0]
    return theta if np.linalg.norm(target - K.tip_position_np(theta)) < 1e-10 else None


def certified(path, theta_start: np.ndarray) -> bool:
    """Every grid point of ``path`` reached by Newton inside 95 % of the bounds, chained from
    ``theta_start`` (to the first point in 10 straight steps)."""
    start, first = K.tip_position_np(theta_start), path.point(0.0)
    theta: np.ndarray | None = theta_start
    for j in range(1, 11):
        theta = _newton(start + (first - start) * (j / 10), theta)
        if theta is None:
            return False
    for xi in GRID:
        theta = _newton(path.point(xi), theta)
        if theta is None or np.any(np.abs(theta) > 0.95 * BOUNDS):
            return False
    return True


def motor_trajectory(rng: np.random.Generator, s: np.ndarray) -> np.ndarray:
    """(len(s), 5) postures of a smooth trajectory, periodic in s with period 1, inside 85 % of the bounds."""
    centre = rng.uniform(-0.45, 0.45, 5) * BOUNDS
    dense = np.linspace(0.0, 1.0, 400, endpoint=False)
    coef = rng.uniform(-1.0, 1.0, (2, 2, 5)) * BOUNDS * np.array([0.15, 0.4, 0.4, 0.4, 0.4])

    def wave(x):
        x = np.asarray(x)[:, None]
        return sum((coef[k, 0] * np.cos(2 * np.pi * (k + 1) * x) + coef[k, 1] * np.sin(2 * np.pi * (k + 1) * x))
                   / (k + 1) for k in range(2))

    # Scale the swing so that the whole trajectory keeps inside 85 % of every bound.
    room = 0.85 * BOUNDS - np.abs(centre)
    scale = min(1.0, float(np.min(room / np.maximum(np.max(np.abs(wave(dense)), axis=0), 1e-12))))
    return centre + scale * wave(s)


def file_path(rng: np.random.Generator, shape: str, tmp_path, k: int):
    """A polyline or waypoints path through the tips of 40 postures of a smooth trajectory, its file
    starting at a random point of it; closed, or (one in three) an open part of it. Returns
    (path, the posture of its first row)."""
    closed = k % 3 != 0
    s0 = rng.uniform(0.0, 1.0)
    s = s0 + (np.arange(40) / 40 if closed else np.linspace(0.0, 0.7, 40))
    theta = motor_trajectory(rng, s)
    tips = K.tip_position_np(theta)
    rows = np.vstack([tips, tips[:1]]) if closed else tips
    file = tmp_path / f"{shape}_{k}.csv"
    file.write_text("x [m],y [m],z [m]\n" + "".join(f"{float(x)!r},{float(y)!r},{float(z)!r}\n" for x, y, z in rows))
    if shape == "waypoints":
        return build_path(PathSpec(path_shape=shape, path_file=str(file))), theta[0]
    # Corners that fit: from a tenth of the shortest segment, halved while two roundings overlap.
    radius = 0.1 * float(np.min(np.linalg.norm(np.diff(rows, axis=0), axis=1)))
    for _ in range(8):
        try:
            return build_path(PathSpec(path_shape=shape, path_file=str(file), path_corner_radius_m=radius)), theta[0]
        except PathError as exc:
            if exc.field != "path_corner_radius_m":
                raise
            radius /= 2.0
    raise AssertionError(f"no corner radius fits {file}")


def ellipse_path(rng: np.random.Generator):
    """An ellipse about the tip of a random posture at which the tip can move every way (the
    Jacobian scaled by the bounds keeps a singular value of 8 mm per bound), and that posture."""
    while True:
        theta = rng.uniform(-0.6, 0.6, 5) * BOUNDS
        if np.linalg.svd(K.tip_jacobian_np(theta) * BOUNDS, compute_uv=False)[-1] > 0.008:
            break
    axes = tuple(rng.uniform(0.001, 0.005, 2))
    turns = rng.choice([-2, -1, 1, 2])  # either way round, one or two loops
    path = Ellipse(tuple(K.tip_position_np(theta)), axes, rng.uniform(0.0, 2 * np.pi), rng.uniform(-0.5, 0.5),
                   2 * np.pi * turns)
    return path, theta


@pytest.mark.parametrize("shape", ["polyline", "waypoints", "ellipse"])
def test_every_path_the_forward_kinematics_draws_is_reached_wherever_its_file_starts(shape, tmp_path):
    rng = np.random.default_rng({"polyline": 101, "waypoints": 202, "ellipse": 303}[shape])
    accepted, redrawn, fallbacks, failures = 0, 0, 0, []
    began = time.perf_counter()
    while accepted < PATHS_PER_SHAPE:
        path, theta0 = ellipse_path(rng) if shape == "ellipse" else file_path(rng, shape, tmp_path, accepted + redrawn)
        if not certified(path, theta0):
            redrawn += 1
            assert redrawn <= PATHS_PER_SHAPE // 2, "the generator draws too many paths it cannot certify"
            continue
        accepted += 1
        try:
            table = reach.posture_table(path, reach.POSTURE_TABLE_POINTS)
        except PathReachError as exc:
            failures.append(str(exc))
            continue
        tips = K.tip_position_np(table)
        assert np.max(np.linalg.norm(tips - path.point(GRID), axis=1)) < 1e-9
        assert np.all(np.abs(table) <= 0.95 * BOUNDS + 1e-12)
        fallbacks += reach_posture(path.point(0.0)).starts > 1
    print(f"{shape}: {accepted} certified paths, {len(failures)} refused, {redrawn} redrawn, {fallbacks} found "
          f"P_d(0) after the first start; {time.perf_counter() - began:.1f} s")
    assert not failures, failures[:3]


CORNERS = [(-5, -4), (7, -4), (7, 8), (-5, 8)]


def rounded_square(tmp_path, start):
    """The 12 mm square of corner radius 2 mm about (1, 2) mm at z = 51 mm, its file starting at ``start`` (mm)."""
    loop = list(CORNERS)
    i = loop.index(start)
    rows = loop[i:] + loop[:i] + [start]
    file = tmp_path / "square.csv"
    file.write_text("x [m],y [m],z [m]\n" + "".join(f"{x / 1000},{y / 1000},0.051\n" for x, y in rows))
    return build_path(PathSpec(path_shape="polyline", path_file=str(file), path_corner_radius_m=0.002))


@pytest.mark.parametrize("corner", CORNERS)
def test_the_rounded_square_is_reached_from_every_corner(tmp_path, corner):
    path = rounded_square(tmp_path, corner)
    # From the straight tool alone P_d(0) is not reached (the search ends about 5 cm from it) ...
    with pytest.raises(K.InverseKinematicsError):
        K.inverse_kinematics(path.point(0.0))
    table = reach.posture_table(path, reach.POSTURE_TABLE_POINTS)  # ... from the roll seeds it is
    assert np.max(np.linalg.norm(K.tip_position_np(table) - path.point(GRID), axis=1)) < 1e-9
    np.testing.assert_array_equal(reach.start_posture(path), table[0])


def test_a_roll_seed_turns_the_tip_about_the_axis():
    theta = np.array([10.0, 20.0, -5.0, 30.0, 12.0])
    phi = 2.3
    turned = theta.copy()
    turned[0] = turned_roll(theta[0], phi, 0.0)
    c, s = math.cos(phi), math.sin(phi)
    expected = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ K.tip_position_np(theta)
    np.testing.assert_allclose(K.tip_position_np(turned), expected, atol=1e-15)
    # The turn nearest the reference, inside the bound: a whole turn from either gives the same tip.
    far = turned_roll(theta[0], phi, 200.0)
    assert abs(far - turned[0] - 2 * np.pi * P.ROLL_REDUCTION) < 1e-9 and abs(far) <= 0.95 * BOUNDS[0]
    assert abs(turned_roll(theta[0], phi, 1e6)) <= 0.95 * BOUNDS[0]


def test_a_failure_says_out_of_reach_only_beyond_the_tool():
    beyond = np.array([0.0, 0.03, 0.05])  # 58 mm from the base: the tool is 56 mm long
    found = reach_posture(beyond)
    assert found.theta is None and found.beyond_tool and found.starts == 1 and np.linalg.norm(beyond) > TOOL_LENGTH_M
    inside = np.array([0.0, 0.0, 0.03])  # on the axis, 30 mm up: inside the tool's length, not reached
    found = reach_posture(inside, np.zeros(5))
    assert found.theta is None and not found.beyond_tool and found.starts == MAX_STARTS and found.closest_m > 1e-3
    text = reach.reach_failure(0.25, inside, found.starts, found.closest_m, found.beyond_tool)
    assert text == (f"P_d(xi = 0.25) = [0.0, 0.0, 0.03] m: no posture found within the motor bounds after "
                    f"{MAX_STARTS} starts; the closest came within {found.closest_m:.3g} m")
    assert "out of reach" not in text
    assert reach.reach_failure(0.0, beyond, 1, 0.01, True) == (
        "P_d(xi = 0) = [0.0, 0.03, 0.05] m is out of reach: it is 0.05831 m from the tool's base, farther than "
        "the tool is long (0.056 m)")
