"""nm_config.c against controller_spec.config_from_parameters + supervisor_from_parameters +
mpc_build.configured_posture_table: every accepted parameter set gives the same configuration,
every rejected one the same message (str(exc)), parameter by parameter.

The parameter values come through tests/native/stubs_config.c (a name -> value table). The
path and the posture table are nm_path.c's and nm_kinematics.c's.
"""

from __future__ import annotations

import ctypes
import math
import re
import subprocess

import numpy as np
import pytest

from fmu_controller import mpc_build
from fmu_controller.controller_spec import PARAMETERS, config_from_parameters, default_parameters, \
    supervisor_from_parameters
from fmu_controller.errors import MpcConfigError
from fmu_controller.native_config_table import write_source as write_config_table
from fmu_controller.native_presets import write_presets_source
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import NATIVE_DIR, build_library, compiler, generated_headers

HERE = NATIVE_DIR.parents[1] / "tests" / "native"
CONFIG_SOURCES = ["nm_config.c", "nm_config_checks.c", "nm_config_path.c", "nm_text.c"]
NM, NT = 5, 6
D = ctypes.c_double


Path_ = ctypes_struct("nm_path")
Supervisor_ = ctypes_struct("nm_supervisor_config")
Config_ = ctypes_struct("nm_config")


def _compiles(sources: list[str], include) -> bool:
    done = subprocess.run([compiler(), "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Werror", "-fsyntax-only",
                           f"-I{NATIVE_DIR}", f"-I{include}", f"-I{generated_headers()}",
                           *(str(NATIVE_DIR / s) for s in sources)],
                          capture_output=True)
    return done.returncode == 0


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    """(lib, real): the configuration library, with the real path and kinematics (``real`` is True)."""
    out = tmp_path_factory.mktemp("config")
    presets = write_presets_source(out)
    real = _compiles(["nm_path.c", "nm_kinematics.c"], out)
    assert real, "nm_path.c and nm_kinematics.c do not compile"
    others = ["nm_path.c", "nm_kinematics.c", "nm_path_file.c", "nm_path_spline.c"]
    lib = build_library(out, [*CONFIG_SOURCES, presets, write_config_table(out), HERE / "stubs_config.c", *others],
                        name="config_test", include=[out])
    lib.stub_values_new.restype = ctypes.c_void_p
    lib.stub_values_free.argtypes = [ctypes.c_void_p]
    lib.stub_set_real.argtypes = [ctypes.c_void_p, ctypes.c_char_p, D]
    lib.stub_set_int.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int]
    lib.stub_set_string.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_char_p]
    lib.nm_config_from_values.argtypes = [ctypes.c_void_p, ctypes.POINTER(Config_), ctypes.c_char_p, ctypes.c_size_t]
    lib.nm_config_free.argtypes = [ctypes.POINTER(Config_)]
    for f in ("size", "offset_posture", "offset_supervisor", "offset_path"):
        getattr(lib, f"stub_config_{f}").restype = ctypes.c_size_t
    return lib, real


def run_c(lib, values: dict, err_len: int = 2048):
    """(config or None, message) of nm_config_from_values for the parameter values, the message
    in a buffer of ``err_len`` bytes (the FMU's is NM_ERR_LEN = 512: a longer message is cut)."""
    v = lib.stub_values_new()
    try:
        for p in PARAMETERS:
            x = values[p.name]
            key = p.name.encode()
            if p.type == "Real":
                lib.stub_set_real(v, key, x)
            elif p.type == "Integer":
                lib.stub_set_int(v, key, x)
            else:
                lib.stub_set_string(v, key, x.encode())
        cfg = Config_()
        err = ctypes.create_string_buffer(err_len)
        ok = lib.nm_config_from_values(v, ctypes.byref(cfg), err, err_len)
        return (cfg if ok else None), err.value.decode()
    finally:
        lib.stub_values_free(v)


def run_python(values: dict):
    """(config, supervisor, posture) or the message of the Python controller's configuration."""
    try:
        config = config_from_parameters(values)
        supervisor = supervisor_from_parameters(values)
    except MpcConfigError as exc:
        return None, str(exc)
    return (config, supervisor), ""


def test_layout_matches_the_header(native):
    lib, _ = native
    assert lib.stub_config_size() == ctypes.sizeof(Config_)
    assert lib.stub_config_offset_posture() == Config_.posture.offset
    assert lib.stub_config_offset_supervisor() == Config_.supervisor.offset
    assert lib.stub_config_offset_path() == Config_.path.offset


def _check_same(cfg, python, real):
    """The C configuration equals Python's, field for field (exactly: the C does Python's operations)."""
    config, sup = python
    assert cfg.horizon == config.horizon and cfg.dt == config.dt_s
    for c_name, py in (("theta_min", config.theta_min_rad), ("theta_max", config.theta_max_rad),
                       ("v_min", config.theta_dot_min_rad_s), ("v_max", config.theta_dot_max_rad_s),
                       ("a_min", config.theta_ddot_min_rad_s2), ("a_max", config.theta_ddot_max_rad_s2),
                       ("tau_min", config.tau_min_mnm), ("tau_max", config.tau_max_mnm), ("w_p", config.w_p),
                       ("w_t", config.w_t), ("w_a", config.w_a), ("w_sigma", config.w_sigma)):
        assert list(getattr(cfg, c_name)) == list(py), c_name
    for name in ("w_s", "posture_weight", "s_ref", "path_period_s", "viability_factor", "feasibility_tol",
                 "fallback_tol_rad"):
        assert getattr(cfg, name) == getattr(config, name), name
    c_up, c_low = config.braking_gains_s()
    assert list(cfg.c_up) == list(c_up) and list(cfg.c_low) == list(c_low)
    assert (cfg.rti_iterations, cfg.qp_max_iter) == (config.rti_iterations, config.qp_max_iter)
    assert cfg.solve_time_budget_s == (config.solve_time_budget_s or 0.0)
    assert cfg.measurement_delay_steps == config.measurement_delay_steps
    assert cfg.velocity_anchor_plan == (config.velocity_anchor == "plan")
    s = cfg.supervisor
    assert (s.enabled, s.torque_steps, s.echo_age_steps) == (int(sup.enabled), sup.torque_steps, sup.echo_age_steps)
    for name in ("tracking_error_m", "motor_gap_rad", "motion_share", "torque_limit_mnm", "stale_rate"):
        assert getattr(s, name) == getattr(sup, name), name
    path = config.path
    if path.shape in ("polyline", "waypoints"):  # the file's piecewise cubic: tests/native/test_path_file.py
        assert cfg.path.shape == 2 and cfg.path.segments == path.segments
        knots = np.ctypeslib.as_array(cfg.path.knots, shape=(cfg.path.segments + 1,))
        assert float(np.max(np.abs(knots - path.knots))) <= 1e-12
    elif path.shape == "circle":
        assert cfg.path.alpha_f == path.alpha_f_rad
        assert cfg.path.shape == 0 and (cfg.path.radius, cfg.path.z) == (path.radius_m, path.z_m)
    else:
        assert cfg.path.shape == 1 and cfg.path.alpha_f == path.alpha_f_rad
        assert list(cfg.path.centre) == list(path.centre_m)
        assert list(cfg.path.u) == path._u.tolist() and list(cfg.path.v) == path._v.tolist()
    posture = np.ctypeslib.as_array(cfg.posture, shape=(cfg.posture_points, NM)).copy()
    if config.posture_weight > 0.0:
        assert posture.shape == (mpc_build.POSTURE_TABLE_POINTS, NM)
        if real:
            expected = mpc_build.configured_posture_table(config)
            return float(np.max(np.abs(posture - expected)))
    else:
        assert posture.shape == (2, NM) and not posture.any()
    return 0.0


def _native_refusal(values: dict, message: str) -> bool:
    """A setting the Python reference runs and the controller core does not: the message names it
    and says why."""
    if "the controller core solves" not in message:
        return False
    for name, bad in (("qp_backend", values["qp_backend"] != "daqp"), ("solver_mode", values["solver_mode"] == "nlp"),
                      ("w_a", values["w_a"] == 0.0), ("w_s", values["w_s"] == 0.0)):
        if bad:
            return message.startswith(f"parameter {name}: ") and repr(values[name]) in message
    return False


def _compare(lib, real, values: dict, differences: list[float]) -> None:
    cfg, message = run_c(lib, values)
    python, py_message = run_python(values)
    if python is None:
        assert cfg is None and message == py_message, values
        return
    if cfg is None and _native_refusal(values, message):
        return
    if cfg is None and message.startswith(("path_radius, path_z:", "ellipse_x, ellipse_y, ")):
        _check_posture_message(values, python[0], message, real)
        return
    assert cfg is not None, message
    try:
        differences.append(_check_same(cfg, python, real))
    finally:
        lib.nm_config_free(ctypes.byref(cfg))


def _check_posture_message(values, config, message, real):
    with pytest.raises(MpcConfigError) as exc:
        mpc_build.configured_posture_table(config)
    # How close the closest failed search came is nm_kinematics.c's (test_kinematics.py: a search
    # that wanders ends where rounding takes it); the rest of the message is this module's.
    pattern = r"the closest came within (\S+) m$"
    head, py_head = re.sub(pattern, "", message), re.sub(pattern, "", str(exc.value))
    assert head == py_head
    closest, py_closest = re.search(pattern, message), re.search(pattern, str(exc.value))
    assert (closest is None) == (py_closest is None)
    if closest is not None:
        assert float(closest.group(1)) > 0.0
        RESIDUALS.append((float(closest.group(1)), float(py_closest.group(1))))


#: (C, Python) closest distances of the points no start reached (kinematics.py's and nm_kinematics.c's).
RESIDUALS: list[tuple[float, float]] = []

BAD_REALS = (math.nan, math.inf, -math.inf, -1.0, 0.0, -0.0, 1e-320, 0.5, 1.0, 1.5, 2.0, 7.0, 1e300, -1e300)
BAD_INTS = (-100000, -2, -1, 0, 1, 2, 5, 6, 30, 1000, 1001, 100000)
BAD_STRINGS = ("", "x", "paper", "tuned", "Paper", "daqp", "qpoases", "osqp", "nlp", "rti", "circle", "ellipse",
               "polyline", "waypoints", "measured", "plan", "it's", 'say "hi"', "both ' and \"", "tab\there\\",
               "line\nbreak\x01\x7f", "kr\u00e4fte.csv")


@pytest.mark.parametrize("p", [p for p in PARAMETERS if p.name != "model_file"], ids=lambda p: p.name)
def test_every_parameter_invalid_and_edge_values(native, p):
    lib, real = native
    bad = {"Real": BAD_REALS, "Integer": BAD_INTS, "String": BAD_STRINGS}[p.type]
    differences: list[float] = []
    for x in bad:
        values = default_parameters()
        values[p.name] = x
        _compare(lib, real, values, differences)
        if p.name == "path_shape":  # the file shapes' own checks, and the ellipse
            values["path_file"] = "systems/suture_zigzag.csv"
            _compare(lib, real, values, differences)


def test_defaults_and_presets(native):
    lib, real = native
    differences: list[float] = []
    for weights in ("paper", "tuned"):
        values = default_parameters()
        values["weights"] = weights
        _compare(lib, real, values, differences)
        cfg, message = run_c(lib, values)
        assert cfg is not None, message
        lib.nm_config_free(ctypes.byref(cfg))
        values["w_p"] = 2e8  # set by hand: the preset leaves it
        values["posture_weight"] = 1e4  # at its default: the preset sets it
        _compare(lib, real, values, differences)
    assert max(differences) <= (1e-9 if real else 0.0)


def test_random_parameter_sets(native):
    """Random bounds, weights, paths and supervisor settings, valid and invalid, against Python."""
    lib, real = native
    rng = np.random.default_rng(11)
    differences: list[float] = []
    for trial in range(300):
        values = default_parameters()
        for p in PARAMETERS:
            if p.type != "Real" or rng.random() > 0.3:
                continue
            values[p.name] = float(rng.choice([p.start * rng.uniform(0.2, 2.0), -p.start, 0.0, rng.standard_normal()]))
        if rng.random() < 0.5:
            values["path_shape"] = "ellipse"
            values["ellipse_heading"], values["ellipse_tilt"] = rng.uniform(-3.0, 3.0, 2).tolist()
            values["ellipse_a"], values["ellipse_b"] = rng.uniform(0.002, 0.02, 2).tolist()
        values["weights"] = str(rng.choice(["paper", "tuned"]))
        values["N"] = int(rng.integers(0, 31))
        values["measurement_delay"] = int(rng.integers(-2, 7))
        values["sup_torque_steps"] = int(rng.integers(0, 1002))
        values["posture_weight"] = float(rng.choice([0.0, 1e4, 3e3]))
        _compare(lib, real, values, differences)


def test_unreachable_paths(native):
    lib, real = native
    for shape, changes in (("circle", {"path_radius": 0.05}), ("circle", {"path_z": 0.2}),
                           ("ellipse", {"ellipse_a": 0.05}), ("ellipse", {"ellipse_z": 0.3, "ellipse_tilt": 0.3})):
        values = default_parameters()
        values["path_shape"] = shape
        values.update(changes)
        cfg, message = run_c(lib, values)
        if real or shape == "circle" and changes.get("path_radius", 0) > 0.03 or changes.get("ellipse_a", 0) > 0.03:
            assert cfg is None
            python, _ = run_python(values)
            _check_posture_message(values, python[0], message, real)
        elif cfg is not None:
            lib.nm_config_free(ctypes.byref(cfg))


def test_native_refusals(native):
    lib, _ = native
    for name, value in (("qp_backend", "qpoases"), ("qp_backend", "osqp"), ("solver_mode", "nlp"), ("w_a", 0.0),
                        ("w_s", 0.0)):
        values = default_parameters()
        values[name] = value
        cfg, message = run_c(lib, values)
        assert cfg is None and _native_refusal(values, message), message
        assert "the controller core solves" in message and ("DAQP" in message or "one QP per step" in message)


def test_a_long_message_is_cut_not_overrun(native):
    """The FMU's buffer is NM_ERR_LEN (512): a longer message (an ellipse out of reach) arrives cut."""
    lib, _ = native
    values = default_parameters()
    values.update(path_shape="ellipse", ellipse_a=0.05000000000000001, ellipse_heading=0.1234567891234567,
                  ellipse_tilt=1.234567891234567e-17, ellipse_x=1.234567891234567e-7, ellipse_y=-1.234567891234567e-7,
                  ellipse_b=0.010000000000000002, alpha_f=12.566370614359174)
    _, full = run_c(lib, values, 2048)
    _, cut = run_c(lib, values, 512)
    assert len(full) > 511 and cut == full[:511]


def test_presets_generator_refuses_what_the_table_cannot_hold(tmp_path):
    from fmu_controller.native_presets import presets_source

    good = tmp_path / "good.toml"
    good.write_text('[vec]\nobtained = "by hand"\nw_p = [1.0, 2.0, 3e9]\nw_s = 5\n')
    text = presets_source(good)
    assert ".w_p_n = 3, .w_p = {1.0, 2.0, 3000000000.0}" in text and ".w_s_n = 1, .w_s = 5.0" in text
    for bad in ("w_p = [1.0, 2.0]", "w_s = -1.0", "w_sigma = 0.0", "w_t = nan", "w_s = [1.0]"):
        path = tmp_path / "bad.toml"
        path.write_text(f'[bad]\nobtained = "by hand"\n{bad}\n')
        with pytest.raises(MpcConfigError, match=r"weight preset \[bad\]"):
            presets_source(path)
