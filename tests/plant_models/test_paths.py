"""Paths as data: every shape's P_d and dP_d/dxi agree in numpy and casadi, the waypoint spline is
C², arc-length parameterized and periodic when closed, the rounded polyline is C¹ with true
arcs, and the spec and the waypoint file reject what they cannot use."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_models.paths import spline as S
from plant_models.paths.errors import PathError
from plant_models.paths.piecewise import PiecewiseCubic
from plant_models.paths.spec import PATH_PARAMETERS, PathSpec, build_path, spec_from_parameters
from plant_models.paths.trig import Circle, Ellipse

Z = 0.05


def write_csv(tmp_path, rows, header="x [m],y [m],z [m]", name="path.csv"):
    path = tmp_path / name
    path.write_text(header + "\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in rows) + "\n")
    return path


def zigzag(n=7, pitch=0.004, width=0.003):
    """A suture-like zig-zag in the plane z = Z."""
    return [(-0.012 + pitch * i, width * (-1) ** i, Z) for i in range(n)]


def loop_points(n=12):
    th = np.linspace(0.0, 2.0 * np.pi, n + 1)
    pts = np.stack([0.012 * np.cos(th), 0.007 * np.sin(th), Z + 0.002 * np.sin(th)], axis=1)
    pts[-1] = pts[0]
    return pts


def shapes(tmp_path):
    """One path of every kind (open and closed where the kind has both)."""
    square = [(0.0, 0.0, Z), (0.01, 0.0, Z), (0.01, 0.01, Z), (0.0, 0.01, Z), (0.0, 0.0, Z)]
    timed = [(1.5 * i + 0.3 * i * i, *p) for i, p in enumerate(zigzag(5))]  # speeding up, then slowing
    return {
        "circle": Circle(0.015, 0.0514, 4 * math.pi),
        "ellipse": Ellipse((0.002, -0.003, 0.05), (0.012, 0.007), 0.4, 0.3, 2 * math.pi),
        "polyline": build_path(PathSpec(path_shape="polyline", path_file=str(write_csv(tmp_path, zigzag(), name="z.csv")),
                                        path_corner_radius_m=0.001)),
        "closed polyline": build_path(PathSpec(path_shape="polyline", path_corner_radius_m=0.002,
                                               path_file=str(write_csv(tmp_path, square, name="sq.csv")))),
        "waypoints": build_path(PathSpec(path_shape="waypoints", path_file=str(write_csv(tmp_path, zigzag(), name="w.csv")))),
        "closed waypoints": build_path(PathSpec(path_shape="waypoints",
                                                path_file=str(write_csv(tmp_path, loop_points(), name="l.csv")))),
        "timed waypoints": build_path(PathSpec(path_shape="waypoints", path_file=str(
            write_csv(tmp_path, timed, header="t [s],x [m],y [m],z [m]", name="t.csv")))),
    }


KINDS = ["circle", "ellipse", "polyline", "closed polyline", "waypoints", "closed waypoints", "timed waypoints"]


@pytest.mark.parametrize("kind", KINDS)
def test_numpy_and_casadi_give_the_same_point_and_tangent(tmp_path, kind):
    import casadi as ca

    path = shapes(tmp_path)[kind]
    xis = np.concatenate([np.linspace(0.0, 1.0, 97), path.knots if hasattr(path, "knots") else [],
                          [0.3333, 1.0, 1.02, 1.5]])
    p_np, dp_np = path.reference(xis)
    for sym in (ca.MX, ca.SX) if path.sx_form else (ca.MX,):  # a path from points looks up its segment: MX
        x = sym.sym("xi")
        f = ca.Function("ref", [x], list(path.casadi_reference(x)))
        for i, xi in enumerate(xis):
            p_ca, dp_ca = (np.array(v).ravel() for v in f(xi))
            np.testing.assert_allclose(p_ca, p_np[i], rtol=0, atol=1e-15)
            np.testing.assert_allclose(dp_ca, dp_np[i], rtol=0, atol=1e-13)
    assert np.all(dp_np[xis >= 1.0] == 0.0)  # the end of the path holds
    np.testing.assert_array_equal(p_np[xis >= 1.0], np.broadcast_to(path.point(1.0), p_np[xis >= 1.0].shape))


@pytest.mark.parametrize("kind", KINDS)
def test_the_tangent_is_the_derivative_of_the_point(tmp_path, kind):
    path = shapes(tmp_path)[kind]
    xi = np.linspace(0.01, 0.99, 301)
    h = 1e-6
    numeric = (path.point(xi + h) - path.point(xi - h)) / (2 * h)
    scale = np.abs(path.tangent(xi)).max()
    np.testing.assert_allclose(path.tangent(xi), numeric, rtol=0, atol=1e-5 * scale)


def test_the_circle_is_equation_4_bit_for_bit():
    xi = np.linspace(0.0, 1.0, 1001)
    r, z, a = 0.015, 0.0514, 4 * math.pi
    expected = np.stack([r * np.cos(a * xi), r * np.sin(a * xi), np.full_like(xi, z)], axis=-1)
    np.testing.assert_array_equal(Circle(r, z, a).point(xi), expected)
    tangent = np.stack([a * (-r * np.sin(a * xi)), a * (r * np.cos(a * xi)), np.zeros_like(xi)], axis=-1)
    np.testing.assert_array_equal(Circle(r, z, a).tangent(xi), tangent)


def test_the_ellipse_has_its_centre_semi_axes_and_tilt():
    e = Ellipse((0.002, -0.003, 0.05), (0.012, 0.007), 0.4, 0.3, 2 * math.pi)
    pts = e.point(np.linspace(0.0, 1.0, 2000, endpoint=False))
    np.testing.assert_allclose(pts.mean(axis=0), (0.002, -0.003, 0.05), atol=1e-12)
    d = np.linalg.norm(pts - (0.002, -0.003, 0.05), axis=1)
    assert d.max() == pytest.approx(0.012, rel=1e-6) and d.min() == pytest.approx(0.007, rel=1e-6)
    np.testing.assert_allclose(e.point(0.0) - (0.002, -0.003, 0.05), 0.012 * np.array([math.cos(0.4), math.sin(0.4), 0]))
    # the plane is tilted by 0.3 rad: its normal makes that angle with z
    normal = np.cross(pts[1] - pts[0], pts[500] - pts[0])
    assert math.acos(abs(normal[2]) / np.linalg.norm(normal)) == pytest.approx(0.3, abs=1e-9)
    assert e.closed and np.allclose(e.point(1.0), e.point(0.0), atol=1e-15)


# --- the waypoint spline ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["waypoints", "closed waypoints"])
def test_the_spline_runs_at_a_constant_speed_in_xi(tmp_path, kind):
    path = shapes(tmp_path)[kind]
    xi = np.linspace(0.0, 1.0, 100001)
    length = np.linalg.norm(np.diff(path.point(xi), axis=0), axis=1).sum()
    speed = np.linalg.norm(path.tangent(xi), axis=1)
    np.testing.assert_allclose(speed, length, rtol=1e-4)  # |dP/dxi| = L: xi = s / L


def _segment_ends(path: PiecewiseCubic, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's ``order``-th derivative at its end, and the next segment's at its start."""
    from plant_models.paths.piecewise import horner

    h = np.diff(path.knots)
    ends = horner(np.moveaxis(path.coef, 1, 0), h[:, None], order)
    starts = horner(np.moveaxis(path.coef, 1, 0), np.zeros((path.segments, 1)), order)
    return ends[:-1], starts[1:]


@pytest.mark.parametrize("kind, orders", [("waypoints", (0, 1, 2)), ("closed waypoints", (0, 1, 2)),
                                          ("timed waypoints", (0, 1, 2)), ("polyline", (0, 1)),
                                          ("closed polyline", (0, 1))])
def test_continuity_at_every_knot(tmp_path, kind, orders):
    path = shapes(tmp_path)[kind]
    for order in orders:
        end, start = _segment_ends(path, order)
        scale = np.abs(start).max()
        np.testing.assert_allclose(end, start, rtol=0, atol=1e-9 * scale, err_msg=f"derivative {order}")


@pytest.mark.parametrize("kind, orders", [("closed waypoints", (0, 1, 2)), ("closed polyline", (0, 1)),
                                          ("circle", (0, 1))])
def test_a_closed_path_is_periodic(tmp_path, kind, orders):
    path = shapes(tmp_path)[kind]
    assert path.closed
    for order in orders:
        if isinstance(path, PiecewiseCubic):
            a, b = path.derivative(0.0, order), path.derivative(1.0, order)
        else:
            a, b = (path.point(0.0), path.point(1.0)) if order == 0 else (path.tangent(0.0), path.tangent(1.0))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.abs(a).max())


def test_an_open_path_is_not_closed(tmp_path):
    assert not shapes(tmp_path)["waypoints"].closed
    assert not shapes(tmp_path)["polyline"].closed


def test_the_spline_passes_through_every_waypoint(tmp_path):
    pts = np.array(zigzag())
    path = shapes(tmp_path)["waypoints"]
    at_knots = path.point(path.knots)  # every waypoint is a knot of the arc-length spline
    assert max(np.linalg.norm(at_knots - p, axis=1).min() for p in pts) < 1e-15
    np.testing.assert_array_equal(path.point(0.0), pts[0])
    np.testing.assert_allclose(path.point(1.0), pts[-1], atol=1e-15)


def test_a_timed_spline_reaches_each_waypoint_at_its_time(tmp_path):
    times = [0.0, 2.0, 3.0, 7.0, 8.0]
    pts = zigzag(5)
    path = build_path(PathSpec(path_shape="waypoints", path_file=str(write_csv(
        tmp_path, [(t, *p) for t, p in zip(times, pts)], header="t [s],x [m],y [m],z [m]"))))
    np.testing.assert_allclose(path.point(np.array(times) / 8.0), pts, atol=1e-15)


def test_a_natural_spline_of_two_points_is_the_straight_segment():
    knots, coef = S.arc_length_spline(np.array([[0.0, 0.0, Z], [0.01, 0.0, Z]]), closed=False)
    path = PiecewiseCubic(knots, coef, shape="waypoints", closed=False)
    xi = np.linspace(0, 1, 11)
    np.testing.assert_allclose(path.point(xi), np.stack([0.01 * xi, 0 * xi, Z + 0 * xi], axis=1), atol=1e-15)


# --- the rounded polyline -----------------------------------------------------------------------------


def test_the_polyline_keeps_its_segments_and_rounds_its_corners_with_circles(tmp_path):
    path = shapes(tmp_path)["closed polyline"]  # the 10 mm square, 2 mm corners
    xi = np.linspace(0.0, 1.0, 40001)
    pts = path.point(xi)
    # every point is on the rounded square: on a side, or 2 mm from a corner's centre
    centres = np.array([(0.002, 0.002), (0.008, 0.002), (0.008, 0.008), (0.002, 0.008)])
    on_side = (np.isclose(pts[:, 0], 0.0, atol=1e-12) | np.isclose(pts[:, 0], 0.01, atol=1e-12)
               | np.isclose(pts[:, 1], 0.0, atol=1e-12) | np.isclose(pts[:, 1], 0.01, atol=1e-12))
    arc = np.abs(np.linalg.norm(pts[:, None, :2] - centres[None], axis=2) - 0.002).min(axis=1)
    assert np.all(on_side | (arc < 1e-9))
    assert np.abs(pts[:, 2] - Z).max() < 1e-15
    length = 4 * 0.006 + 2 * math.pi * 0.002
    np.testing.assert_allclose(np.linalg.norm(path.tangent(xi), axis=1), length, rtol=1e-6)
    np.testing.assert_allclose(path.point(0.0), (0.002, 0.0, Z), atol=1e-15)  # where side 1 leaves corner 1


def test_a_corner_radius_too_large_for_a_segment_names_the_rows(tmp_path):
    file = write_csv(tmp_path, zigzag())  # 7.2 mm segments, turns of 112.6°: a rounding takes 1.5 R of each
    with pytest.raises(PathError, match=r"path_corner_radius_m: expected at most 0\.0024037\d* m for the corners at "
                                        r"rows 3 and 4 of .*path\.csv .* got 0\.004") as info:
        build_path(PathSpec(path_shape="polyline", path_file=str(file), path_corner_radius_m=0.004))
    assert info.value.field == "path_corner_radius_m"


def test_a_polyline_that_reverses_is_rejected(tmp_path):
    file = write_csv(tmp_path, [(0, 0, Z), (0.01, 0, Z), (0.005, 0, Z)])
    with pytest.raises(PathError, match="reversal of the direction at row 3 of"):
        build_path(PathSpec(path_shape="polyline", path_file=str(file)))


# --- the spec and the file ------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, field, match", [
    (dict(path_shape="spiral"), "path_shape",
     r"path_shape: expected one of \['circle', 'ellipse', 'polyline', 'waypoints'\], got 'spiral'"),
    (dict(path_radius_m=0.0), "path_radius_m", "path_radius_m: expected a finite number > 0, got 0.0"),
    (dict(path_z_m=math.nan), "path_z_m", "path_z_m: expected a finite number, got nan"),
    (dict(path_ellipse_axes_m=(0.01, -0.002)), "path_ellipse_axes_m",
     r"path_ellipse_axes_m\[1\]: expected a finite number > 0, got -0.002"),
    (dict(path_ellipse_centre_m=(0.0, math.inf, 0.05)), "path_ellipse_centre_m",
     r"path_ellipse_centre_m\[1\]: expected a finite number"),
    (dict(path_ellipse_tilt_rad=math.nan), "path_ellipse_tilt_rad", "path_ellipse_tilt_rad: expected a finite number"),
    (dict(path_corner_radius_m=0.0), "path_corner_radius_m", "path_corner_radius_m: expected a finite number > 0"),
    (dict(path_shape="waypoints"), "path_file", "path_file: expected the waypoint CSV of the waypoints path, got ''"),
    (dict(path_file="p.csv"), "path_file", "path_file: expected '' for path_shape 'circle'"),
])
def test_the_spec_rejects_a_wrong_field_naming_it(kwargs, field, match):
    with pytest.raises(PathError, match=match) as info:
        PathSpec(**kwargs)
    assert info.value.field == field


@pytest.mark.parametrize("text, match", [
    ("x [m],y [m]\n0,0\n1,1\n", r"row 1: expected a column 'z \[m\]', got columns \['x \[m\]', 'y \[m\]'\]"),
    ("x [m],y [m],z [mm]\n0,0,0\n1,1,1\n", r"row 1, column 'z \[mm\]': expected one of"),
    ("x [m],y [m],z [m]\n0,0,0.05\n", "expected at least 2 points, got 1"),
    ("x [m],y [m],z [m]\n", "expected at least 2 points, got 0"),
    ("", "expected a header with"),
    ("# a comment\nx [m],y [m],z [m]\n0,0,0.05\n\n0.01,nan,0.05\n", r"row 5, column 'y \[m\]': expected a finite number, got 'nan'"),
    ("x [m],y [m],z [m]\n0,0,0.05\n0.01,abc,0.05\n", r"row 3, column 'y \[m\]': expected a finite number, got 'abc'"),
    ("x [m],y [m],z [m]\n0,0,0.05\n0.01,0\n", "row 3: expected 3 cells"),
    ("x [m],y [m],z [m]\n0,0,0.05\n0,0,0.05\n0.01,0,0.05\n", "row 3: expected a point apart from the previous row's"),
    ("t [s],x [m],y [m],z [m]\n0,0,0,0.05\n1,0.01,0,0.05\n1,0.02,0,0.05\n",
     r"row 4, column 't \[s\]': expected a time after the previous row's 1.0, got 1.0"),
    ("x [m],y [m],z [m]\n0,0,0.05\n0.01,0,0.05\n0,0,0.05\n", "expected at least 3 distinct points for a closed path"),
])
def test_a_bad_waypoint_file_is_rejected_naming_file_row_and_column(tmp_path, text, match):
    file = tmp_path / "bad.csv"
    file.write_text(text)
    with pytest.raises(PathError, match=match) as info:
        build_path(PathSpec(path_shape="waypoints", path_file=str(file)))
    assert str(file) in str(info.value)
    assert info.value.field == "path_file"


def test_a_missing_file_and_a_timed_polyline_are_rejected(tmp_path):
    with pytest.raises(PathError, match="expected a readable CSV file of waypoints, got '.*nope.csv'"):
        build_path(PathSpec(path_shape="waypoints", path_file=str(tmp_path / "nope.csv")))
    file = write_csv(tmp_path, [(0.0, 0, 0, Z), (1.0, 0.01, 0, Z)], header="t [s],x [m],y [m],z [m]")
    with pytest.raises(PathError, match=r"column 't \[s\]': expected no times for a polyline"):
        build_path(PathSpec(path_shape="polyline", path_file=str(file)))


def test_the_fmu_parameters_set_the_fields_they_name():
    values = {p.name: (p.index or 0) + 0.25 * k + 0.001 for k, p in enumerate(PATH_PARAMETERS) if p.unit}
    values.update(path_shape="ellipse")
    spec = spec_from_parameters(values)
    for p in PATH_PARAMETERS:
        got = getattr(spec, p.field) if p.index is None else getattr(spec, p.field)[p.index]
        assert got == values.get(p.name, "")
    assert spec_from_parameters({}) == PathSpec()
