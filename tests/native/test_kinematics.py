"""nm_kinematics.c against plant_models/kinematics.py and plant_models/paths/reach.py.

The path is a stand-in (stubs_kinematics.c): a table of Python's P_d at numpy's linspace grid,
looked up by the exact xi, so the posture table is checked on its own (and on its xi grid).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pytest

from fmu_controller.mpc_build import POSTURE_TABLE_POINTS
from fmu_controller.native_constants import HEADER_NAME, constants, header_text
from plant_models import kinematics as K
from plant_models import params as P
from plant_models.paths import reach
from plant_models.paths.errors import PathReachError
from plant_models.paths.spec import PathSpec, build_path
from plant_models.paths.trig import Circle, Ellipse
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, ptr

SYSTEMS = Path(__file__).resolve().parents[2] / "systems"
STUB = Path(__file__).with_name("stubs_kinematics.c")
BOUNDS = np.asarray(P.THETA_MAX_RAD)


NmPath = ctypes_struct("nm_path")
NmReach = ctypes_struct("nm_reach")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("kinematics")
    (out / HEADER_NAME).write_text(header_text())
    lib = build_library(out, ["nm_kinematics.c", STUB], name="kinematics", include=[out])
    dp = ctypes.POINTER(ctypes.c_double)
    lib.nm_tip_position.argtypes = [dp, dp]
    lib.nm_tip_jacobian.argtypes = [dp, dp]
    lib.nm_inverse_kinematics.argtypes = [dp, dp, dp, dp]
    lib.nm_inverse_kinematics_counted.argtypes = [dp, dp, dp, dp, ctypes.POINTER(ctypes.c_int)]
    lib.nm_posture_table.argtypes = [ctypes.POINTER(NmPath), ctypes.c_int, dp, ctypes.POINTER(NmReach)]
    lib.nm_reach_posture.argtypes = [dp, dp, dp, ctypes.POINTER(NmReach)]
    return lib


def c_tip(lib, theta):
    theta, p = np.ascontiguousarray(theta, dtype=float), np.empty(3)
    lib.nm_tip_position(ptr(theta), ptr(p))
    return p


def c_jac(lib, theta):
    theta, j = np.ascontiguousarray(theta, dtype=float), np.empty((3, P.N_MOTORS))
    lib.nm_tip_jacobian(ptr(theta), ptr(j))
    return j


def c_ik(lib, target, guess):
    target, out, res, steps = np.ascontiguousarray(target, dtype=float), np.empty(P.N_MOTORS), np.zeros(1), \
        ctypes.c_int(-1)
    g = None if guess is None else ptr(np.ascontiguousarray(guess, dtype=float))
    ok = lib.nm_inverse_kinematics_counted(ptr(target), g, ptr(out), ptr(res), ctypes.byref(steps))
    return bool(ok), out, float(res[0]), steps.value


def py_ik(target, guess, monkeypatch):
    """Python's inverse_kinematics and its step count (Jacobians evaluated), or its error."""
    calls = []
    original = K.tip_and_jacobian_np

    def counted(theta):
        calls.append(1)
        return original(theta)

    # Python evaluates the tip and the Jacobian at every step, the converged one too; the C the
    # Jacobian only past the check: its count is one less on a success.
    with monkeypatch.context() as m:
        m.setattr(K, "tip_and_jacobian_np", counted)
        try:
            return True, K.inverse_kinematics(target, guess), np.nan, len(calls) - 1
        except K.InverseKinematicsError as exc:
            return False, None, exc.residual_m, len(calls)


def states(seed: int, count: int) -> np.ndarray:
    """Random postures inside the bounds, beyond them (asin's domain: NaN), and edge values."""
    rng = np.random.default_rng(seed)
    inside = rng.uniform(-1.0, 1.0, (count, P.N_MOTORS)) * BOUNDS
    outside = rng.uniform(-1.5, 1.5, (count // 4, P.N_MOTORS)) * BOUNDS
    edge = [np.zeros(5), BOUNDS, -BOUNDS, np.full(5, np.nan), np.full(5, np.inf), np.array([np.inf, 0, 0, 0, 0]),
            np.array([0, np.nan, 0, 0, 0]), np.array([1e-300, -0.0, 5e-324, 0, 0]), np.array([0, 0, 0, 0, -np.inf])]
    return np.vstack([inside, outside, np.array(edge, dtype=float)])


def close(c, p, scale):
    """Equal NaN pattern; elsewhere within 1e-12 of ``scale`` (the size of the quantity)."""
    c, p = np.asarray(c), np.asarray(p)
    assert np.array_equal(np.isnan(c), np.isnan(p))
    ok = ~np.isnan(p)
    diff = np.abs(c[ok] - p[ok])
    assert np.all(diff <= 1e-12 * scale), (c, p)
    return float(diff.max(initial=0.0)) / scale


def test_constants_header_reads_back_the_python_doubles():
    text = header_text()
    for name, value in constants().items():
        literal = next(line for line in text.splitlines() if line.startswith(f"#define {name} "))
        assert float(literal.split("(")[1].rstrip(")")) == value
    assert constants()["NM_KIN_THETA_MAX_2"] == P.THETA_MAX_RAD[2]


def test_tip_position_and_jacobian_follow_python(lib):
    worst_p = worst_j = 0.0
    for theta in states(1, 400):
        p = np.asarray(K.tip_position_np(theta), dtype=float)
        worst_p = max(worst_p, close(c_tip(lib, theta), p, 0.06))
        jac = np.asarray(K.tip_jacobian_np(theta), dtype=float)
        worst_j = max(worst_j, close(c_jac(lib, theta), jac, 0.06))
    print(f"tip: worst |C - Python| / 0.06 m = {worst_p:.3g}; jacobian: {worst_j:.3g}")
    # At the straight tool the tip is on the axis: both give exact zeros there.
    assert np.array_equal(c_tip(lib, np.zeros(5))[:2], [0.0, 0.0])
    assert c_tip(lib, np.zeros(5))[2] == P.HOME_TIP_Z_M or abs(c_tip(lib, np.zeros(5))[2] - P.HOME_TIP_Z_M) < 1e-17


def test_tip_position_would_see_a_wrong_chain(lib):
    theta = np.array([30.0, 20.0, -10.0, 15.0, 40.0])
    p = np.asarray(K.tip_position_np(theta), dtype=float)
    assert not np.allclose(c_tip(lib, theta[[0, 2, 1, 3, 4]]), p, rtol=0, atol=1e-9)


def test_inverse_kinematics_follows_python(lib, monkeypatch):
    rng = np.random.default_rng(7)
    worst = 0.0
    cases = []
    for _ in range(40):  # reachable targets: tips of postures, from no guess and from a nearby one
        theta = rng.uniform(-0.8, 0.8, 5) * BOUNDS
        target = np.asarray(K.tip_position_np(theta))
        # From theta * 2 (clipped to the bounds) the search often ends out of reach: failures too.
        cases += [(target, None), (target, theta + rng.normal(0, 2.0, 5)), (target, theta * 2.0)]
    far = [np.array([0.0, 0.0, 0.2]), np.array([0.1, 0.0, 0.03]), np.array([0.0, -0.08, 0.0])]  # beyond reach
    cases += [(t, None) for t in far]
    cases += [(np.array([0.015, 0.0, 0.0514]), None),       # the paper's path, start
              (np.array([0.0, 0.0, P.HOME_TIP_Z_M]), None)]  # the home tip: reached at once
    failed, agreed, stable = 0, 0, 0
    for target, guess in cases:
        ok_p, theta_p, res_p, steps_p = py_ik(target, guess, monkeypatch)
        ok_c, theta_c, res_c, steps_c = c_ik(lib, target, guess)
        assert ok_c == ok_p and steps_c == steps_p, (target, guess, steps_c, steps_p)
        if ok_p:
            # Some wild guesses make a search that wanders before it lands: Python's own answer then
            # moves by up to 1e-6 rad when the target moves by 1e-15 of itself. Held to 1e-10 rad
            # where Python's answer is stable under that change (most targets).
            moved = K.inverse_kinematics(target * (1.0 + 1e-15), guess)
            if np.max(np.abs(moved - theta_p)) < 1e-11:
                worst = max(worst, float(np.max(np.abs(theta_c - theta_p))))
                assert np.max(np.abs(theta_c - theta_p)) < 1e-10
                stable += 1
            continue
        # 300 steps that do not converge can amplify rounding as the wandering answers above:
        # the residual is held to Python's where Python's own is stable under that target change.
        failed += 1
        try:
            K.inverse_kinematics(target * (1.0 + 1e-15), guess)
            continue
        except K.InverseKinematicsError as exc:
            if abs(exc.residual_m - res_p) > 1e-12 * res_p:
                continue
        agreed += 1
        assert abs(res_c - res_p) <= 1e-9 * abs(res_p), (target, guess, res_c, res_p)
    assert failed >= 8 and agreed >= 3 and stable >= 80, (failed, agreed, stable)
    print(f"inverse kinematics: worst |C - Python| = {worst:.3g} rad over {stable} stable targets; "
          f"{agreed} of {failed} failures stable, at Python's residual")


def test_inverse_kinematics_of_nan_fails_without_a_number(lib):
    # Python's SVD of a NaN Jacobian raises LinAlgError; the C ends out of reach with a NaN residual.
    ok, _, res, steps = c_ik(lib, np.array([np.nan, 0.0, 0.05]), None)
    assert not ok and np.isnan(res) and steps == 300
    with pytest.raises(np.linalg.LinAlgError):
        K.inverse_kinematics([np.nan, 0.0, 0.05])


def c_table(lib, path, points):
    xis = np.linspace(0.0, 1.0, points)
    knots, coef = np.ascontiguousarray(xis), np.ascontiguousarray(path.point(xis), dtype=float)
    stand_in = NmPath(segments=points, knots=ptr(knots), coef=ptr(coef))
    table, why = np.zeros((points, P.N_MOTORS)), NmReach()
    first = lib.nm_posture_table(ctypes.byref(stand_in), points, ptr(table), ctypes.byref(why))
    return first, table, why


def ellipse_path():
    return Ellipse((0.002, -0.0015, 0.0514), (0.015, 0.011), 0.5, 0.15, 12.566370614359172)


def zigzag_path():
    return build_path(PathSpec(path_shape="polyline", path_file=str(SYSTEMS / "suture_zigzag.csv"),
                               path_corner_radius_m=0.0015))


@pytest.mark.parametrize("make", [lambda: Circle(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD), ellipse_path,
                                  zigzag_path], ids=["circle", "ellipse", "suture_zigzag"])
def test_posture_table_follows_python(lib, make, monkeypatch):
    path = make()
    expected = reach.posture_table(path, POSTURE_TABLE_POINTS)
    first, table, _ = c_table(lib, path, POSTURE_TABLE_POINTS)
    assert first == -1
    worst = float(np.max(np.abs(table - expected)))
    print(f"posture table ({path.shape}): worst |C - Python| = {worst:.3g} rad")
    assert worst < 1e-10
    # Per point, from the same guess, the C takes as many steps as Python.
    guess = None
    for i, xi in enumerate(np.linspace(0.0, 1.0, POSTURE_TABLE_POINTS)):
        target = path.point(xi)
        _, _, _, steps_p = py_ik(target, guess, monkeypatch)
        _, _, _, steps_c = c_ik(lib, target, guess)
        assert steps_c == steps_p, (i, steps_c, steps_p)
        guess = expected[i]


@pytest.mark.parametrize("points", [1, 2, 7])
def test_posture_table_grid_is_numpys_linspace(lib, points):
    path = Circle(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD)
    first, table, _ = c_table(lib, path, points)  # an xi off numpy's grid would find no point (NaN)
    assert first == -1
    assert np.max(np.abs(table - reach.posture_table(path, points))) < 1e-10


def test_posture_table_names_the_first_point_out_of_reach(lib):
    path = Circle(0.04, P.PATH_Z_M, P.PATH_ALPHA_F_RAD)  # 40 mm: beyond the tool's reach
    with pytest.raises(PathReachError) as raised:
        reach.posture_table(path, 21)
    first, _, why = c_table(lib, path, 21)
    assert first == int(round(raised.value.xi * 20))
    assert why.closest_m > 1e-9
    # A path out of reach only from some point on: the first failing index, not 0.
    pts = np.linspace(0.0, 1.0, 9)

    class Growing(Circle):
        def point(self, xi):
            r = np.where(np.asarray(xi) > 0.6, 0.04, P.PATH_RADIUS_M)
            a = self.alpha_f_rad * np.asarray(xi, dtype=float)
            return np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, self.z_m)], axis=-1)

    growing = Growing(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD)
    first, _, _ = c_table(lib, growing, 9)
    assert first == int(np.argmax(pts > 0.6))


def c_reach(lib, target, previous):
    target, out, why = np.ascontiguousarray(target, dtype=float), np.empty(P.N_MOTORS), NmReach()
    prev = None if previous is None else ptr(np.ascontiguousarray(previous, dtype=float))
    ok = lib.nm_reach_posture(ptr(target), prev, ptr(out), ctypes.byref(why))
    return bool(ok), out, why


def rounded_square(tmp_path, start):
    """The 12 mm square of corner radius 2 mm about (1, 2) mm at z = 51 mm, its file starting at ``start`` (mm)."""
    loop = [(-5, -4), (7, -4), (7, 8), (-5, 8)]
    i = loop.index(start)
    rows = loop[i:] + loop[:i] + [start]
    file = tmp_path / f"square_{i}.csv"
    file.write_text("x [m],y [m],z [m]\n" + "".join(f"{x / 1000},{y / 1000},0.051\n" for x, y in rows))
    return build_path(PathSpec(path_shape="polyline", path_file=str(file), path_corner_radius_m=0.002))


@pytest.mark.parametrize("corner", range(4))
def test_posture_table_of_the_rounded_square_follows_python(lib, tmp_path, corner):
    # From each corner the straight tool alone does not reach P_d(0): the roll seeds do, in both.
    path = rounded_square(tmp_path, [(-5, -4), (7, -4), (7, 8), (-5, 8)][corner])
    from plant_models.posture_search import reach_posture

    found = reach_posture(path.point(0.0), None)
    assert found.theta is not None and found.starts > 1
    ok, theta, _ = c_reach(lib, path.point(0.0), None)
    assert ok and np.max(np.abs(theta - found.theta)) < 1e-10
    expected = reach.posture_table(path, POSTURE_TABLE_POINTS)
    first, table, _ = c_table(lib, path, POSTURE_TABLE_POINTS)
    assert first == -1
    assert np.max(np.abs(table - expected)) < 1e-10


def test_reach_posture_follows_python_on_seeded_and_continued_targets(lib):
    from plant_models.posture_search import MAX_STARTS, reach_posture

    rng = np.random.default_rng(11)
    cases = []
    for _ in range(50):  # tips of postures, from the straight tool and from a far posture
        theta = rng.uniform(-0.85, 0.85, 5) * BOUNDS
        target = np.asarray(K.tip_position_np(theta))
        cases += [(target, None), (target, -theta)]
    cases += [(np.array([0.0, 0.0, 0.2]), None), (np.array([0.02, 0.03, 0.0]), None)]  # beyond the tool
    multi = stable = 0
    for target, previous in cases:
        py = reach_posture(target, previous)
        # A search that wanders (test_inverse_kinematics_follows_python) makes Python's own outcome
        # change when the target moves by 1e-15 of itself: held to Python's only where it does not.
        again = reach_posture(target * (1.0 + 1e-15), previous)
        if (again.theta is None) != (py.theta is None) or again.starts != py.starts or (
                py.theta is not None and np.max(np.abs(again.theta - py.theta)) > 1e-11):
            continue
        stable += 1
        ok, theta, why = c_reach(lib, target, previous)
        assert ok == (py.theta is not None), (target, previous)
        if ok:
            assert np.max(np.abs(theta - py.theta)) < 1e-10
            multi += py.starts > 1
        else:
            assert why.starts == py.starts <= MAX_STARTS and bool(why.beyond_tool) == py.beyond_tool
    assert stable >= 70 and multi >= 5, (stable, multi)
    print(f"reach_posture: {stable} of {len(cases)} targets stable in Python, {multi} found after the first start")
