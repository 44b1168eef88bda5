"""The generated C of the shipped horizons against the casadi functions it is generated from.

The QP pieces and the answer check must give the numbers of ``qp_parts_function`` and
``answer_check_function`` (which the Python controller runs), and the horizon table must hold
the Python layouts' offsets, since every native module indexes the vectors through it.
"""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from fmu_controller import answer_check
from fmu_controller.mpc_build import BUNDLED_HORIZONS
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_problem import config_part, config_parameters, decision_layout, parameter_layout, row_count
from fmu_controller.native_sources import (CHECK_IN_FIELDS, CHECK_OUT_FIELDS, PARAM_FIELDS, PARTS_FIELDS,
                                           horizon_layouts, write_horizon_sources)
from fmu_controller.solve_path import qp_parts_function
from plant_models import params as P
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, ptr

#: The flags the Python controller compiles these functions with (compiled_function.COMPILE_FLAGS),
#: which keep the compile of the long straight-line code short.
FLAGS = ("-O1", "-fno-tree-dominator-opts", "-fno-tree-fre", "-fno-tree-pre")


Horizon = ctypes_struct("nm_horizon")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("generated")
    sources = write_horizon_sources(out / "src")
    lib = build_library(out, sources, name="generated", flags=FLAGS)
    lib.nm_horizon_find.restype = ctypes.POINTER(Horizon)
    lib.nm_horizon_find.argtypes = [ctypes.c_int]
    return lib


def _equal(c: np.ndarray, py: np.ndarray) -> None:
    assert np.array_equal(np.isnan(c), np.isnan(py)), "NaN in one output only"
    wild = ~np.isfinite(py)
    assert np.array_equal(c[wild & ~np.isnan(py)], py[wild & ~np.isnan(py)]), "infinities differ"
    ok = ~wild
    diff = np.abs(c[ok] - py[ok])
    bound = 1e-14 * np.abs(py[ok])
    assert np.all(diff <= bound), f"largest difference {diff.max():.3e} at |value| {np.abs(py[ok])[diff.argmax()]:.3e}"


def _parameters(rng: np.random.Generator, n: int, config: MpcConfig, scale: float) -> np.ndarray:
    layout = parameter_layout(n)
    p = scale * rng.standard_normal(layout.size)
    p[layout["xi0"]] = rng.uniform(0.0, 1.2)
    p[layout["s_bar"]] = rng.uniform(-0.2, 1.2, n)
    tail = config_parameters(config)
    p[config_part(layout)] = tail * rng.uniform(0.5, 2.0, tail.size) if scale else tail
    return p


def test_table_lists_the_bundled_horizons(lib):
    count = ctypes.c_int.in_dll(lib, "nm_horizon_count").value
    assert count == len(BUNDLED_HORIZONS)
    assert list((ctypes.c_int * count).in_dll(lib, "nm_horizon_list")) == list(BUNDLED_HORIZONS)
    for n in (0, 1, 15, 31, -10):
        assert not lib.nm_horizon_find(n)


@pytest.mark.parametrize("n", BUNDLED_HORIZONS)
def test_layout_offsets_are_the_python_layouts(lib, n):
    h = lib.nm_horizon_find(n).contents
    assert h.n == n and h.z_size == decision_layout(n).size == 12 * n and h.rows == row_count(n)
    layouts = horizon_layouts(n)
    for part in ("p", "parts", "check_in", "check_out"):
        got = {f: getattr(getattr(h, part), f) for f in layouts[part]}
        assert got == layouts[part], part
    # The named starts themselves, independently of the field mapping.
    assert h.p.size == parameter_layout(n).size and h.p.config == parameter_layout(n)["w_p"].start
    assert h.p.dp_d == parameter_layout(n)["dp_d"].start
    assert h.check_in.bounds == answer_check.input_layout(n)["theta_min"].start
    assert h.check_out.worst == answer_check.output_layout(n).size - 3


@pytest.mark.parametrize("n", BUNDLED_HORIZONS)
def test_qp_parts_equal_casadi(lib, n):
    h = lib.nm_horizon_find(n).contents
    fn = qp_parts_function(n, P.STEP_S)
    rng = np.random.default_rng(n)
    config = MpcConfig()
    for trial in range(12):
        p = _parameters(rng, n, config, scale=(0.0, 0.1, 1.0, 10.0)[trial % 4])
        out = np.full(h.parts.size, np.nan)
        assert h.qp_parts(ptr(p), ptr(out)) == 0
        _equal(out, np.asarray(fn(p)).ravel())


@pytest.mark.parametrize("n", BUNDLED_HORIZONS)
def test_answer_check_equals_casadi(lib, n):
    h = lib.nm_horizon_find(n).contents
    fn = answer_check.answer_check_function(n, P.STEP_S)
    rng = np.random.default_rng(100 + n)
    config = MpcConfig()
    for trial in range(12):
        q = answer_check.input_buffer(config, n)
        q[:h.check_in.bounds] = (0.01, 0.3, 3.0)[trial % 3] * rng.standard_normal(h.check_in.bounds)
        if trial % 4 == 3:  # s beyond [0, 1] and xi near its end: the clipped branches
            z = decision_layout(n)
            q[z["s"]] = rng.uniform(-1.0, 2.0, n)
            q[h.check_in.xi0] = 0.999
        out = np.full(h.check_out.size, np.nan)
        assert h.answer_check(ptr(q), ptr(out)) == 0
        _equal(out, np.asarray(fn(q)).ravel())


def test_answer_check_maxima_match_the_c_library_fmax(lib):
    """The native code inlines casadi's fmax (native_sources.INLINE_FMAX): the worst violations
    must be the Python's to the bit, a NaN entry ignored and the sign of a zero maximum kept (with
    z = 0, -s and -sigma are -0.0, so the box maximum is a zero whose sign is fmax's choice)."""
    n = BUNDLED_HORIZONS[0]
    h = lib.nm_horizon_find(n).contents
    fn = answer_check.answer_check_function(n, P.STEP_S)
    z = decision_layout(n)
    worst = slice(h.check_out.worst, h.check_out.worst + 3)
    a_max = answer_check.input_layout(n)["a_max"].start
    for nan_at in (None, z["a"].start, z["s"].start + 2, z["sigma"].start + 3):
        q = answer_check.input_buffer(MpcConfig(), n)
        if nan_at is None:  # a_0 at its bound: +0.0, then the -0.0 of -s: fmax(+0, -0) is -0
            q[z["a"].start] = q[a_max]
        else:
            q[nan_at] = np.nan
        out = np.full(h.check_out.size, np.nan)
        assert h.answer_check(ptr(q), ptr(out)) == 0
        py = np.asarray(fn(q)).ravel()
        assert np.isfinite(py[worst][0]), "a NaN entry is ignored by fmax"
        assert np.array_equal(out[worst], py[worst], equal_nan=True)
        assert np.array_equal(np.signbit(out[worst]), np.signbit(py[worst]))
    assert np.signbit(out[worst][0]), "the case of a -0.0 maximum was reached"


def test_non_finite_inputs_propagate_like_casadi(lib):
    n = BUNDLED_HORIZONS[0]
    h = lib.nm_horizon_find(n).contents
    fn = qp_parts_function(n, P.STEP_S)
    p = _parameters(np.random.default_rng(7), n, MpcConfig(), scale=1.0)
    p[parameter_layout(n)["v0"].start] = np.inf
    p[parameter_layout(n)["mp"].start + 3] = np.nan
    out = np.zeros(h.parts.size)
    h.qp_parts(ptr(p), ptr(out))
    py = np.asarray(fn(p)).ravel()
    assert np.isnan(py).any()
    _equal(out, py)


def test_the_headers_layouts_have_the_python_layouts_fields_in_order():
    """nm_types.h's layout structs, which the generated table fills, name the fields
    native_sources writes, in its order."""
    for typedef, fields in (("nm_param_layout", PARAM_FIELDS), ("nm_parts_layout", PARTS_FIELDS),
                            ("nm_check_in_layout", CHECK_IN_FIELDS), ("nm_check_out_layout", CHECK_OUT_FIELDS)):
        assert [name for name, _ in ctypes_struct(typedef)._fields_] == list(fields), typedef
