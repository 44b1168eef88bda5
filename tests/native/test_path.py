"""nm_path.c against plant_models/paths: the circle, the ellipse and the piecewise cubics that
build_path makes of a waypoint file (polyline and spline), at random xi, at the knots, past the
ends, and at NaN and infinities."""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np
import pytest

from plant_models.paths.piecewise import PiecewiseCubic
from plant_models.paths.spec import PathSpec, build_path
from plant_models.paths.trig import Circle, Ellipse
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, ptr

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

D3 = ctypes.c_double * 3
ROOT = Path(__file__).resolve().parents[2]
CIRCLE, ELLIPSE, PIECEWISE = 0, 1, 2


CPath = ctypes_struct("nm_path")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    lib = build_library(tmp_path_factory.mktemp("path"), ["nm_path.c"])
    P = ctypes.POINTER(ctypes.c_double)
    lib.nm_path_point.argtypes = [ctypes.POINTER(CPath), ctypes.c_double, P]
    lib.nm_path_reference.argtypes = [ctypes.POINTER(CPath), ctypes.c_int, P, P, P]
    lib.nm_path_free.argtypes = [ctypes.POINTER(CPath)]
    return lib


def c_path(path):
    """The nm_path of a Python path, and the arrays it points into (kept alive by the caller)."""
    if isinstance(path, Circle):
        return CPath(shape=CIRCLE, radius=path.radius_m, z=path.z_m, alpha_f=path.alpha_f_rad), ()
    if isinstance(path, Ellipse):
        return CPath(shape=ELLIPSE, alpha_f=path.alpha_f_rad, centre=D3(*path.centre_m), u=D3(*path._u),
                     v=D3(*path._v)), ()
    knots, coef = np.ascontiguousarray(path.knots), np.ascontiguousarray(path.coef.reshape(-1))
    return CPath(shape=PIECEWISE, segments=path.segments, knots=ptr(knots), coef=ptr(coef)), (knots, coef)


def file_paths():
    csv = str(ROOT / "systems" / "suture_zigzag.csv")
    return [build_path(PathSpec(path_shape="polyline", path_file=csv, path_corner_radius_m=0.0015)),
            build_path(PathSpec(path_shape="waypoints", path_file=csv))]


def random_trig(rng):
    alpha = float(rng.choice([4 * math.pi, 2 * math.pi, rng.uniform(-20, 20)]))
    if rng.random() < 0.5:
        return Circle(rng.uniform(0.001, 0.03), rng.uniform(0.02, 0.06), alpha)
    return Ellipse(rng.uniform(-0.01, 0.01, 3) + [0, 0, 0.05], rng.uniform(0.001, 0.02, 2), rng.uniform(-4, 4),
                   rng.uniform(-1.5, 1.5), alpha)


def xis(rng, path, n=400):
    x = [rng.uniform(0.0, 1.0, n), rng.uniform(-0.5, 1.5, n // 4),
         np.array([0.0, -0.0, 1.0, 1.0 - 1e-16, 1e-300, -1e-300, np.nan, np.inf, -np.inf, 2.0, -1.0])]
    if isinstance(path, PiecewiseCubic):
        k = path.knots
        x += [k, np.nextafter(k, 2.0), np.nextafter(k, -1.0)]
    return np.ascontiguousarray(np.concatenate(x))


def worst_rel(got, want) -> float:
    """Largest |got - want| / max(1, |want|) (the path's values are metres, below 1), NaN where
    they disagree on NaN."""
    got, want = np.asarray(got), np.asarray(want)
    if not np.array_equal(np.isnan(got), np.isnan(want)):
        return math.nan
    ok = ~np.isnan(want)
    if not np.array_equal(got[ok & np.isinf(want)], want[ok & np.isinf(want)]):
        return math.nan
    fin = ok & np.isfinite(want)
    return float(np.max(np.abs(got[fin] - want[fin]) / np.maximum(np.abs(want[fin]), 1e-300), initial=0.0))


def check(lib, path, x) -> float:
    cp, keep = c_path(path)
    worst = 0.0
    got = np.empty(3)
    for xi in x:
        lib.nm_path_point(ctypes.byref(cp), float(xi), ptr(got))
        worst = max(worst, worst_rel(got, path.point(xi)))
    p, dp = np.empty((x.size, 3)), np.empty((x.size, 3))
    lib.nm_path_reference(ctypes.byref(cp), x.size, ptr(x), ptr(p), ptr(dp))
    want_p, want_dp = path.reference(x)
    worst = max(worst, worst_rel(p, want_p), worst_rel(dp, want_dp))
    return worst


def test_trig_paths(lib):
    rng = np.random.default_rng(1)
    worst = max(check(lib, path, xis(rng, path)) for path in [random_trig(rng) for _ in range(200)])
    # np.sin / np.cos may take numpy's own vector kernels, not libm's: the last bit can differ
    assert worst <= 1e-12, worst


def test_piecewise_paths(lib):
    rng = np.random.default_rng(2)
    for path in file_paths():
        assert path.segments > 5
        worst = check(lib, path, xis(rng, path, 3000))
        assert worst == 0.0, (path, worst)  # the same IEEE operations: exact


def test_piecewise_segment_choice(lib):
    """Each knot opens its segment (side="right"); a wrong segment would still be near the curve
    for a C1 path, so a curve with jumps between its segments shows it."""
    rng = np.random.default_rng(3)
    knots = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 1.0, 9)), [1.0]])
    path = PiecewiseCubic(knots, rng.normal(size=(10, 4, 3)), shape="waypoints", closed=False)
    assert check(lib, path, xis(rng, path, 2000)) == 0.0


def test_reference_past_the_end(lib):
    path = file_paths()[0]
    cp, keep = c_path(path)
    x = np.array([1.0, 1.5, 0.999, np.nan])
    p, dp = np.empty((4, 3)), np.empty((4, 3))
    lib.nm_path_reference(ctypes.byref(cp), 4, ptr(x), ptr(p), ptr(dp))
    assert np.all(dp[:2] == 0.0) and np.all(dp[2, :2] != 0.0) and np.all(np.isnan(dp[3]))
    assert np.array_equal(p[1], path.point(1.0))


def test_free(lib):
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    cp = CPath(shape=PIECEWISE, segments=1)
    cp.knots = ctypes.cast(libc.malloc(16), ctypes.POINTER(ctypes.c_double))
    cp.coef = ctypes.cast(libc.malloc(96), ctypes.POINTER(ctypes.c_double))
    lib.nm_path_free(ctypes.byref(cp))
    assert not cp.knots and not cp.coef and cp.segments == 0
    lib.nm_path_free(ctypes.byref(cp))  # again: nothing left to free
