"""nm_path_file.c and nm_path_spline.c against plant_models/paths: the waypoint reader and every
PathFileError it words, the spline solves, and the whole build (knots, coefficients and P_d on a
fine xi grid) of spec.build_path for the polyline and spline of waypoint files, open, closed and
timed."""

from __future__ import annotations

import ctypes
import os

import numpy as np
import pytest

from plant_models.paths.errors import PathError
from plant_models.paths.spec import PathSpec, build_path
from plant_models.paths.spline import spline_coefficients
from plant_models.paths.waypoint_file import read_waypoints
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, ptr
from tests.native.test_path import CPath

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DATA = os.path.join("tests", "native", "data")
FILES = ["systems/suture_zigzag.csv", f"{DATA}/path_closed.csv", f"{DATA}/path_timed.csv",
         f"{DATA}/path_timed_closed.csv"]
P = ctypes.POINTER(ctypes.c_double)


CWaypoints = ctypes_struct("nm_waypoints")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    lib = build_library(tmp_path_factory.mktemp("path_file"), ["nm_path.c", "nm_path_file.c", "nm_path_spline.c", "nm_text.c"])
    lib.nm_path_build_file.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_double, ctypes.POINTER(CPath),
                                       ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_int)]
    lib.nm_read_waypoints.argtypes = [ctypes.c_char_p, ctypes.POINTER(CWaypoints), ctypes.c_char_p, ctypes.c_size_t]
    lib.nm_waypoints_free.argtypes = [ctypes.POINTER(CWaypoints)]
    lib.nm_spline_coefficients.argtypes = [ctypes.c_int, P, P, ctypes.c_int, P]
    lib.nm_path_point.argtypes = [ctypes.POINTER(CPath), ctypes.c_double, P]
    lib.nm_path_free.argtypes = [ctypes.POINTER(CPath)]
    return lib


@pytest.fixture(autouse=True)
def at_root(monkeypatch):
    monkeypatch.chdir(ROOT)   # relative names are relative to the working directory, in both


def c_build(lib, file, shape, radius):
    """(CPath or None, message, corner field) of nm_path_build_file."""
    path, err, corner = CPath(), ctypes.create_string_buffer(2048), ctypes.c_int(-1)
    ok = lib.nm_path_build_file(str(file).encode(), shape == "polyline", radius, ctypes.byref(path), err, 2048,
                                ctypes.byref(corner))
    return (path if ok else None), err.value.decode(), corner.value


def py_build(file, shape, radius):
    try:
        return build_path(PathSpec(path_shape=shape, path_file=str(file), path_corner_radius_m=radius)), None
    except PathError as exc:
        return None, exc


def compare(lib, file, shape, radius):
    """The largest differences (knots; coef as |dc_k| h^k, each power's share of P over its
    segment, m; P_d on a fine xi grid, m) of one build; messages equal if it fails. (A knot one
    bit off changes a short segment's c3 by more than that bit: the spline passes the same
    points, so the coefficients are weighed by what they move.)"""
    path, message, corner = c_build(lib, file, shape, radius)
    py, exc = py_build(file, shape, radius)
    if py is None:
        assert path is None and message == str(exc), (file, shape)
        assert corner == (exc.field == "path_corner_radius_m")
        return None
    assert path is not None, message
    try:
        assert path.shape == 2 and path.segments == py.segments
        knots = np.ctypeslib.as_array(path.knots, shape=(path.segments + 1,)).copy()
        coef = np.ctypeslib.as_array(path.coef, shape=(path.segments, 4, 3)).copy()
        xi = np.concatenate([np.linspace(0.0, 1.0, 20001), py.knots])
        p = np.empty(3)
        got = np.array([(lib.nm_path_point(ctypes.byref(path), x, ptr(p)), p.copy())[1] for x in xi])
    finally:
        lib.nm_path_free(ctypes.byref(path))
    return (float(np.max(np.abs(knots - py.knots))),
            float(np.max(np.abs(coef - py.coef) * (np.diff(py.knots)[:, None, None] ** np.arange(4)[None, :, None]))),
            float(np.max(np.abs(got - py.point(xi)))))


def test_builds_match_python(lib, tmp_path):
    rng = np.random.default_rng(7)
    cases = [(f, s, r) for f in FILES for s in ("polyline", "waypoints") for r in (0.0015, 0.002, 0.0005, 0.01)]
    for i in range(12):   # random open and closed point sets, some with times
        n = int(rng.integers(2, 12))
        pts = rng.uniform(-0.02, 0.02, (n, 3)) + [0.0, 0.0, 0.05]
        closed = n >= 4 and rng.random() < 0.5
        if closed:
            pts[-1] = pts[0]
        head = "x [m],y [m],z [m]"
        rows = [",".join(repr(float(v)) for v in p) for p in pts]
        if rng.random() < 0.3:
            times = np.cumsum(rng.uniform(0.1, 3.0, n))
            head += ",t [s]"
            rows = [f"{r},{t!r}" for r, t in zip(rows, times.tolist())]
        f = tmp_path / f"random_{i}.csv"
        f.write_text("\n".join([head, *rows]) + "\n")
        cases += [(f, s, r) for s in ("polyline", "waypoints") for r in (0.0005, 0.002)]
    worst = np.zeros(3)
    built = 0
    for case in cases:
        got = compare(lib, *case)
        if got is not None:
            built += 1
            worst = np.maximum(worst, got)
    print(f"builds {built} of {len(cases)}: knots {worst[0]:.3g}, coef {worst[1]:.3g} m, P_d {worst[2]:.3g} m")
    assert built > 30
    assert worst[0] <= 1e-15 and worst[1] < 1e-12 and worst[2] < 1e-12


def test_spline_coefficients(lib):
    rng = np.random.default_rng(3)
    worst = 0.0
    for k in list(range(1, 12)) + [50, 200]:
        for periodic in (False, True):
            if periodic and k < 3:
                continue
            u = np.ascontiguousarray(np.concatenate([[0.0], np.cumsum(rng.uniform(0.01, 2.0, k))]))
            y = np.ascontiguousarray(rng.normal(size=(k + 1, 3)))
            if periodic:
                y[-1] = y[0]
            want = spline_coefficients(u, y, periodic=periodic)
            got = np.zeros((k, 4, 3))
            assert lib.nm_spline_coefficients(k, ptr(u), ptr(y), int(periodic), ptr(got)) == 1
            worst = max(worst, float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want)))))
    print(f"spline_coefficients: largest relative difference {worst:.3g}")
    assert worst < 1e-12


def c_read(lib, file):
    wp, err = CWaypoints(), ctypes.create_string_buffer(4096)
    if not lib.nm_read_waypoints(str(file).encode(), ctypes.byref(wp), err, 4096):
        return None, err.value.decode()
    try:
        n = wp.n
        out = (np.ctypeslib.as_array(wp.points, shape=(n, 3)).copy(),
               np.ctypeslib.as_array(wp.times, shape=(n,)).copy() if wp.times else None,
               tuple(wp.rows[i] for i in range(n)))
    finally:
        lib.nm_waypoints_free(ctypes.byref(wp))
    return out, ""


def check_read(lib, file):
    """The C reader and read_waypoints agree: the same numbers to the bit, or the same message."""
    got, message = c_read(lib, file)
    try:
        wp = read_waypoints(file)
    except PathError as exc:
        assert got is None and message == str(exc), (file, open(file, "rb").read())
        return str(exc)
    assert got is not None, (message, open(file, "rb").read())
    assert np.array_equal(got[0], wp.points) and got[2] == wp.rows
    assert (got[1] is None) == (wp.times_s is None) and (got[1] is None or np.array_equal(got[1], wp.times_s))
    return None


HEAD = "x [m],y [m],z [m]\n"
GOOD = "0.01,0.0,0.05\n0.0,0.01,0.05\n-0.01,0.0,0.05\n"
BAD_FILES = {
    "empty": b"",
    "comments_only": b"# nothing\n\n   \n,,\n",
    "unknown_column": b"x [m],y [m],z [mm]\n1,2,3\n",
    "empty_column": b"x [m],,y [m],z [m]\n",
    "twice": b"x [m],y [m],x [m],z [m]\n",
    "missing": b"x [m],z [m]\n1,2\n3,4\n",
    "quote_in_name": b"x [m],\"it's\",z [m]\n",
    "one_point": (HEAD + "1,2,3\n").encode(),
    "no_points": HEAD.encode(),
    "short_row": (HEAD + "1,2,3\n4,5\n").encode(),
    "long_row": (HEAD + "1,2,3\n4,5,6,7\n").encode(),
    "text_cell": (HEAD + "1,2,3\n4,abc,6\n").encode(),
    "empty_cell": (HEAD + "1,2,3\n4,,6\n").encode(),
    "inf_cell": (HEAD + "1,2,3\n4,inf,6\n").encode(),
    "nan_cell": (HEAD + "1,2,nan\n4,5,6\n").encode(),
    "overflow": (HEAD + "1,2,3\n4,1e999,6\n").encode(),
    "hex": (HEAD + "1,2,3\n4,0x10,6\n").encode(),
    "underscore_bad": (HEAD + "1,2,3\n4,1__0,6\n").encode(),
    "underscore_end": (HEAD + "1,2,3\n4,10_,6\n").encode(),
    "two_dots": (HEAD + "1,2,3\n4,1.2.3,6\n").encode(),
    "exp_only": (HEAD + "1,2,3\n4,1e,6\n").encode(),
    "repeated": (HEAD + "0.01,0.0,0.05\n0.01,0.0,0.05\n").encode(),
    "nearly_repeated": (HEAD + "0.01,0.0,0.05\n0.0100000000005,0.0,0.05\n").encode(),
    "time_back": b"x [m],y [m],z [m],t [s]\n0,0,0,0\n1,0,0,2\n2,0,0,1.5\n",
    "time_same": b"t [s],x [m],y [m],z [m]\n0.5,0,0,0\n0.5,1,0,0\n",
    "time_text": b"t [s],x [m],y [m],z [m]\n0.5,0,0,0\nsoon,1,0,0\n",
    "latin1": b"x [m],y [m],z [m]\n1,2,3\n4,5,6\xe9\n",
    "bad_start": b"\xff" + HEAD.encode(),
    "truncated": HEAD.encode() + b"1,2,3\n\xe2\x82",
    "bad_continuation": HEAD.encode() + b"1,2,3\xe2\x82A\n",
    "surrogate": HEAD.encode() + b"\xed\xa0\x80\n",
    "bom": b"\xef\xbb\xbf" + HEAD.encode() + GOOD.encode(),
    "unicode_name": "x [m],y [µm],z [m]\n".encode(),
    "doubled_quote": b"\"x [m]\",\"y [m]\",z [m]\n\"1\",2,3\n\"4\"\"\",5,6\n",
    "tab_name": b"x [m],\"y\t[m]\",z [m]\n",
}
GOOD_FILES = {
    "nbsp_strip": "x [m],\u00a0y [m]\u00a0,z [m]\n1,2,3\n1,3,3\n".encode(),
    "plain": (HEAD + GOOD).encode(),
    "crlf": (HEAD + GOOD).replace("\n", "\r\n").encode(),
    "cr": (HEAD + GOOD).replace("\n", "\r").encode(),
    "spaces": b"  x [m] , y [m],\tz [m]\n 1 , 2 ,3 \n\n# comment, 1, 2\n  # indented comment\n4,5,6\n",
    "quoted": b"\"x [m]\",\"y [m]\",z [m]\n\"1\",2,3\n\"4\",\"5\",6\n",
    "quote_tail": b"x [m],y [m],z [m]\n\"1\"5,2,3\n4,5,6\n",
    "multiline_quote": b"x [m],y [m],z [m]\n\"1\n2\",2,3\n4,5,6\n7,8,9\n",
    "open_quote": b"x [m],y [m],z [m]\n1,2,3\n4,5,\"6",
    "underscores": (HEAD + "1_000.5,2,3\n4,+5e-3,-6.\n.5,1E+2,1e1_0\n").encode(),
    "reordered": b"z [m],t [s],y [m],x [m]\n1,0,2,3\n4,1e-9,5,6\n",
    "formfeed_lines": b"x [m],y [m],z [m]\x0c1,2,3\x0b4,5,6\x1c7,8,9\n",
    "unicode_lines": "x [m],y [m],z [m]\u20281,2,3\u00854,5,6\n".encode(),
    "blank_cells_row": b"x [m],y [m],z [m]\n,,\n1,2,3\n4,5,6\n",
    "trailing_comma_comment": b"# a,b,\nx [m],y [m],z [m]\n1,2,3\n4,5,6",
}


def test_reader_messages(lib, tmp_path):
    seen = set()
    for name, data in {**BAD_FILES, **GOOD_FILES}.items():
        f = tmp_path / f"{name}.csv"
        f.write_bytes(data)
        message = check_read(lib, f)
        assert (message is not None) == (name in BAD_FILES), (name, message)
        if message:
            seen.add(message.split(": ", 1)[1].split(" ")[:3].__str__())
    for missing in ("no_such_file.csv", str(tmp_path / "nowhere" / "x.csv"), str(tmp_path)):
        assert check_read(lib, missing).startswith("expected a readable CSV file of waypoints, got ")
    assert len(seen) >= 8


def test_reader_random_files(lib, tmp_path):
    """Random cells (numbers, words, quotes, spaces, comments, blank lines) in random layouts."""
    rng = np.random.default_rng(11)
    pieces = ["1", "0.5", "-2e-3", " 3 ", "\"4\"", "\"5,6\"", "", " ", "#", "# x", "abc", "1_0", "inf", "\"", "'",
              "x [m]", "y [m]", "z [m]", "t [s]", "0.25", "1e-12", "7.0", "\t8\t"]
    read = failed = 0
    for i in range(600):
        head = list(rng.permutation(["x [m]", "y [m]", "z [m]", "t [s]"])[: int(rng.integers(2, 5))])
        lines = [",".join(head)]
        for _ in range(int(rng.integers(0, 6))):
            if rng.random() < 0.15:
                lines.append(str(rng.choice(["", "# comment", " ,, ", "\"\""])))
            elif rng.random() < 0.6:
                lines.append(",".join(repr(float(v)) for v in rng.uniform(-1, 1, len(head))))
            else:
                lines.append(",".join(str(rng.choice(pieces)) for _ in range(int(rng.integers(1, 6)))))
        f = tmp_path / f"fuzz_{i}.csv"
        f.write_text(str(rng.choice(["\n", "\r\n"])).join(lines) + str(rng.choice(["", "\n"])))
        if check_read(lib, f) is None:
            read += 1
        else:
            failed += 1
    assert read > 10 and failed > 100


def test_build_messages(lib, tmp_path):
    """build_path's own refusals and rounded_polyline's, with the field that names the parameter."""
    files = {
        "closed_two": HEAD + "0,0,0.05\n0.01,0,0.05\n0,0,0.05\n",
        "closed_three": HEAD + "0,0,0.05\n0.01,0,0.05\n0,0.01,0.05\n0,0,0.05\n",
        "reversal": HEAD + "0,0,0.05\n0.01,0,0.05\n0.0,0.0000001,0.05\n",
        "tight": HEAD + "0,0,0.05\n0.01,0,0.05\n0.01,0.001,0.05\n0.0,0.001,0.05\n",
        "straight": HEAD + "0,0,0.05\n0.01,0,0.05\n0.02,0,0.05\n",
        "two_points": HEAD + "0,0,0.05\n0.01,0,0.05\n",
        "timed_polyline": "x [m],y [m],z [m],t [s]\n0,0,0.05,0\n0.01,0,0.05,1\n",
    }
    failures = set()
    for name, text in files.items():
        f = tmp_path / f"{name}.csv"
        f.write_text(text)
        for shape in ("polyline", "waypoints"):
            for radius in (0.0001, 0.002, 0.05):
                if compare(lib, f, shape, radius) is None:
                    failures.add(py_build(f, shape, radius)[1].args[0].split(":")[0 if "radius" in name else -1][:20])
    assert len(failures) >= 3
