"""Side by side: the native controller step (through ctypes) and the Python MpcController it
follows, on the same inputs (tests/native/test_controller.py).

ctypes mirrors of the nm_types.h structures the step takes and gives, the nm_config of an
MpcConfig (as nm_config.c would build it, which these tests do not need), the library of the
step's modules, a Pair of controllers compared field by field every step, and a closed loop
that drives a Pair.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np

from fmu_controller import mpc_build, safety
from fmu_controller.answer_check import input_layout
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.native_config_table import param_values
from fmu_controller.mpc_problem import parameter_layout
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.supervisor import SupervisorConfig
from fmu_controller.torque_model import TorqueModel
from fmu_controller.torque_networks_compiled import weight_vector
from plant_models.contract import PLAN_POINTS
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import NATIVE_DIR, build_library, compiler, fill_params

MODEL_FILE = Path(__file__).resolve().parents[2] / "fmu_controller" / "data" / "torque_ann.npz"
PROBE = Path(__file__).with_name("probe_controller.c")  # the step's vectors, for the comparison
C_SOURCES = NATIVE_DIR.parent / "c_sources"  # the torque networks' C, shared with the Python controller
NM, NT = 5, 6
#: The flags the generated code is compiled with (tests/native/test_generated.py).
GEN_FLAGS = ("-O1", "-fno-tree-dominator-opts", "-fno-tree-fre", "-fno-tree-pre")
TOL = 1e-9
#: Horizons the library is built for: the default, and one longer than the stream (PLAN_POINTS).
HORIZONS = (10, 20)
#: What the native solve path adds to a failed DAQP's return status (nm_qp).
NO_RESCUE = "no qpOASES in the native controller"
D = ctypes.c_double


NmPath = ctypes_struct("nm_path")
NmSupervisorConfig = ctypes_struct("nm_supervisor_config")
NmConfig = ctypes_struct("nm_config")
NmTorqueModel = ctypes_struct("nm_torque_model")
NmStepInput = ctypes_struct("nm_step_input")
NmCommand = ctypes_struct("nm_command")
NmStepResult = ctypes_struct("nm_step_result")


#: The modules the step needs (each may be split into more files of the same stem).
STEP_MODULES = ("nm_controller", "nm_plan_stream", "nm_intake", "nm_fallback", "nm_safety", "nm_path", "nm_kinematics",
                "nm_supervisor", "nm_torque", "nm_qp")


#: Files that are not the step's: the FMU layers, the core API over them, and the configuration.
NOT_STEP = ("nm_fmi", "nm_config", "nm_generated", "nm_core")


def step_sources() -> list[Path]:
    """The C files of the step: every module's but NOT_STEP's (modules may be split into helper files)."""
    return sorted(p for p in NATIVE_DIR.glob("nm_*.c") if not p.stem.startswith(NOT_STEP))


def _global(lib_path: Path) -> ctypes.CDLL:
    """Loaded with its symbols visible to the libraries loaded after it (they link against it)."""
    return ctypes.CDLL(str(lib_path), mode=ctypes.RTLD_GLOBAL)


def build_controller_library(out: Path, *, extra_sources: tuple[Path, ...] = (),
                             defines: tuple[str, ...] = ()) -> ctypes.CDLL:
    """The step's modules, DAQP and the generated code of HORIZONS compiled into ``out``, loaded
    with the argument types set (skips without a compiler; a step module missing is a failure).
    ``extra_sources`` and ``defines`` go into the step's library (the fault injection's)."""
    compiler()
    missing = [m for m in STEP_MODULES if not any(p.stem.startswith(m) for p in step_sources())]
    assert not missing, f"native step modules missing: {missing}"
    from cosim.packaging.daqp_source import DAQP_FLAGS, daqp_sources
    from fmu_controller.native_sources import write_horizon_sources

    daqp = daqp_sources()
    # Each part with the flags it is built with elsewhere: DAQP with its setup.py's (its sums are
    # reassociated there), the generated code with the Python controller's.
    build_library(out, list(daqp.c_files), name="daqp", include=list(daqp.include_dirs),
                  flags=DAQP_FLAGS)
    keep = [_global(out / "libdaqp.so")]
    build_library(out, write_horizon_sources(out / "gen", HORIZONS), name="gen", flags=GEN_FLAGS)
    keep.append(_global(out / "libgen.so"))
    lib = build_library(out, [*step_sources(), PROBE, *extra_sources], name="controller",
                        include=[out / "gen", C_SOURCES, *daqp.include_dirs], flags=("-O2", *defines))
    lib._keep = keep
    lib.nm_controller_create.restype = ctypes.c_void_p
    lib.nm_controller_create.argtypes = [ctypes.POINTER(NmConfig), ctypes.POINTER(NmTorqueModel), ctypes.c_char_p,
                                         ctypes.c_size_t]
    lib.nm_controller_step.argtypes = [ctypes.c_void_p, ctypes.POINTER(NmStepInput), ctypes.POINTER(NmStepResult)]
    lib.nm_controller_free.argtypes = [ctypes.c_void_p]
    lib.nm_controller_brake_decel.restype = D
    lib.nm_controller_brake_decel.argtypes = [ctypes.c_void_p]
    lib.nm_torque_load.argtypes = [ctypes.c_char_p, ctypes.POINTER(NmTorqueModel), ctypes.c_char_p, ctypes.c_size_t]
    lib.nm_torque_free.argtypes = [ctypes.POINTER(NmTorqueModel)]
    for name in ("nm_probe_parameters", "nm_probe_check_input"):
        getattr(lib, name).restype = ctypes.POINTER(D)
        getattr(lib, name).argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)]
    return lib




def _fill(array, values):
    for i, x in enumerate(values):
        array[i] = float(x)


def native_config(config: MpcConfig, supervisor: SupervisorConfig, posture: np.ndarray) -> NmConfig:
    """The nm_config of ``config`` (a circle path), as nm_config.c would build it."""
    cfg = NmConfig()
    cfg.horizon, cfg.dt = config.horizon, config.dt_s
    for name, field in (("theta_min", "theta_min_rad"), ("theta_max", "theta_max_rad"),
                        ("v_min", "theta_dot_min_rad_s"), ("v_max", "theta_dot_max_rad_s"),
                        ("a_min", "theta_ddot_min_rad_s2"), ("a_max", "theta_ddot_max_rad_s2"),
                        ("tau_min", "tau_min_mnm"), ("tau_max", "tau_max_mnm"), ("w_p", "w_p"), ("w_t", "w_t"),
                        ("w_a", "w_a"), ("w_sigma", "w_sigma")):
        _fill(getattr(cfg, name), getattr(config, field))
    cfg.w_s, cfg.posture_weight, cfg.s_ref = config.w_s, config.posture_weight, config.s_ref
    cfg.path_period_s, cfg.viability_factor = config.path_period_s, config.viability_factor
    c_up, c_low = config.braking_gains_s()
    _fill(cfg.c_up, c_up)
    _fill(cfg.c_low, c_low)
    path = config.path
    assert type(path).__name__ == "Circle"
    cfg.path.shape, cfg.path.radius, cfg.path.z, cfg.path.alpha_f = 0, path.radius_m, path.z_m, path.alpha_f_rad
    cfg.rti_iterations, cfg.qp_max_iter = config.rti_iterations, config.qp_max_iter
    cfg.feasibility_tol, cfg.fallback_tol_rad = config.feasibility_tol, config.fallback_tol_rad
    cfg.solve_time_budget_s = -1.0 if config.solve_time_budget_s is None else config.solve_time_budget_s
    cfg.measurement_delay_steps = config.measurement_delay_steps
    cfg.velocity_anchor_plan = int(config.velocity_anchor == "plan")
    s = cfg.supervisor
    s.enabled, s.tracking_error_m, s.motor_gap_rad = int(supervisor.enabled), supervisor.tracking_error_m, \
        supervisor.motor_gap_rad
    s.motion_share, s.torque_limit_mnm, s.torque_steps = supervisor.motion_share, supervisor.torque_limit_mnm, \
        supervisor.torque_steps
    s.echo_age_steps, s.stale_rate = supervisor.echo_age_steps, supervisor.stale_rate
    fill_params(cfg.params, param_values(config, supervisor))
    cfg._posture = np.ascontiguousarray(posture, dtype=float)
    cfg.posture_points = cfg._posture.shape[0]
    cfg.posture = cfg._posture.ctypes.data_as(ctypes.POINTER(D))
    return cfg


class Pair:
    """The Python and the native controller of one configuration, stepped together."""

    def __init__(self, lib, config: MpcConfig, supervisor: SupervisorConfig = SupervisorConfig()) -> None:
        self.lib = lib
        model = TorqueModel.load(MODEL_FILE)
        self.py = MpcController(config, model, supervisor=supervisor)
        table = mpc_build.configured_posture_table(config)
        self.table = table
        posture = table if config.posture_weight > 0.0 else np.zeros((2, NM))
        self.cfg = native_config(config, supervisor, posture)
        self.model = NmTorqueModel()
        err = ctypes.create_string_buffer(512)
        lib.nm_torque_load(str(MODEL_FILE).encode(), ctypes.byref(self.model), err, 512)
        assert self.model.w and not err.value, err.value
        w = weight_vector(model)
        assert self.model.nw == w.size
        native_w = np.ctypeslib.as_array(self.model.w, shape=(w.size,))
        assert np.array_equal(np.isnan(native_w), np.zeros(w.size, bool))
        native_w[:] = w  # the same weights, bit for bit
        self.native_w, self.w = native_w, w
        h1, h2 = model.hidden
        self.w3_first = h1 * 10 + h1 + h2 * h1 + h2  # the first network's first output weight
        self.c = lib.nm_controller_create(ctypes.byref(self.cfg), ctypes.byref(self.model), err, 512)
        assert self.c, err.value
        assert lib.nm_controller_brake_decel(self.c) == self.py.brake_decel
        self.results: list = []
        self.worst = 0.0
        self.statuses: set[int] = set()
        self.vector_diffs: dict[str, float] = {}

    def poison(self, value: float = math.nan) -> None:
        """One output weight of the first network set to ``value`` in both controllers' models (a
        NaN: its torque, and so the linearization, NaN); ``value`` None: the trained weight again."""
        value = self.w[self.w3_first] if value is None else value
        networks = self.py._networks
        assert networks is not None, "the Python controller runs the compiled networks"
        for fn in networks.functions:
            fn.input[self.w3_first] = value
        self.native_w[self.w3_first] = value

    def close(self):
        self.lib.nm_controller_free(self.c)
        self.lib.nm_torque_free(ctypes.byref(self.model))

    def step(self, k, theta, v, tau, *, valid=True, applied_step=-1, applied_point=0):
        inp = NmStepInput()
        _fill(inp.theta, theta)
        _fill(inp.theta_dot, v)
        _fill(inp.tau, tau)
        inp.state_valid, inp.applied_step, inp.applied_point, inp.step_index = int(valid), applied_step, \
            applied_point, k
        out = NmStepResult()
        self.lib.nm_controller_step(self.c, ctypes.byref(inp), ctypes.byref(out))
        r = self.py.step(np.array(theta, float), np.array(v, float), state_valid=valid, tau_meas=np.array(tau, float),
                         applied_step=applied_step, applied_point=applied_point, step_index=k)
        self.compare(k, r, out)
        self.results.append(r)
        self.statuses.add(int(r.status))
        return r

    def compare(self, k, r, out):
        where = f"step {k} (status {MpcStatus(r.status).name})"
        assert out.status == int(r.status), f"{where}: C status {out.status}"
        assert out.command_valid == int(r.command_valid), where
        assert out.cmd_step == r.cmd_step, f"{where}: cmd_step C {out.cmd_step} Python {r.cmd_step}"
        assert out.fault == r.fault and out.halted == int(r.halted), where
        assert out.fault_reason.decode() == r.fault_reason, where
        assert out.iterations == r.iterations, f"{where}: iterations C {out.iterations} Python {r.iterations}"
        c_ret, py_ret = out.solver_return.decode(), r.solver_return
        cut = py_ret.find(" exceeded (")  # the measured solve time differs
        if cut >= 0:
            c_ret, py_ret = c_ret[:c_ret.find(" exceeded (")], py_ret[:cut]
        assert c_ret == py_ret, f"{where}: solver_return C {c_ret!r} Python {py_ret!r}"
        pairs = [(np.array(out.command.theta), r.command.theta_rad),
                 (np.array(out.command.theta_dot), r.command.theta_dot_rad_s),
                 (np.array(out.command.theta_ddot), r.command.theta_ddot_rad_s2),
                 (np.array(out.stream_theta), r.stream_theta_rad.ravel()),
                 (np.array(out.stream_theta_dot), r.stream_theta_dot_rad_s.ravel()),
                 (np.array(out.tau_pred), r.tau_pred_mnm),
                 (np.array([out.s0, out.xi, out.xi_measured, out.slack_max, out.lin_err_max]),
                  np.array([r.s0, r.xi, r.xi_measured, r.slack_max_mnm, r.lin_err_max_mnm]))]
        for c_val, py_val in pairs:
            py_val = np.asarray(py_val, float)
            assert np.array_equal(np.isnan(c_val), np.isnan(py_val)), f"{where}: NaN in one only"
            ok = np.isfinite(py_val)
            assert np.array_equal(c_val[~ok & ~np.isnan(py_val)], py_val[~ok & ~np.isnan(py_val)]), where
            diff = np.abs(c_val[ok] - py_val[ok])
            if diff.size:
                self.worst = max(self.worst, float(diff.max()))
                assert diff.max() <= TOL, f"{where}: difference {diff.max():.3e}\nC {c_val}\nPython {py_val}"
        assert out.total_s >= 0.0 and out.solver_s >= 0.0 and out.linearization_s >= 0.0
        self.compare_vectors(where)

    def vector(self, name: str) -> np.ndarray:
        size = ctypes.c_int()
        data = getattr(self.lib, name)(self.c, ctypes.byref(size))
        return np.ctypeslib.as_array(data, shape=(size.value,)).copy()

    def compare_vectors(self, where: str) -> None:
        """The last solve's parameter vector and answer-check input, piece by piece."""
        for name, py_vec, layout in (("nm_probe_parameters", self.py._p, parameter_layout(self.py.n)),
                                     ("nm_probe_check_input", self.py._check_in, input_layout(self.py.n))):
            c_vec = self.vector(name)
            assert c_vec.shape == py_vec.shape, (name, c_vec.shape, py_vec.shape)
            for piece, sl in layout.items():
                c_piece, py_piece = c_vec[sl], py_vec[sl]
                bad = ~((c_piece == py_piece) | (np.isnan(c_piece) & np.isnan(py_piece)))
                if bad.any():
                    diff = float(np.nanmax(np.abs(c_piece - py_piece)))
                    self.vector_diffs[piece] = max(self.vector_diffs.get(piece, 0.0), diff)


def run_loop(pair: Pair, steps: int, *, echo=None, measure=None, seed=0):
    """A closed loop: the robot measured at the plan point the echo names, plus a servo's lag and
    noise. ``echo(k, labels)`` -> (applied_step, applied_point), default lock-step (the last
    cmd_step, point 0); ``measure(k, theta, v)`` may change the measurement (-> theta, v, valid)."""
    rng = np.random.default_rng(seed)
    start = pair.table[0].copy()
    labels: list[int] = []  # cmd_step of every sent command, in order
    streams: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # by label: the streamed points
    for k in range(steps):
        ks, j = echo(k, labels) if echo is not None else ((labels[-1], 0) if labels else (-1, 0))
        if ks in streams and 0 <= j < PLAN_POINTS:
            points, speeds = streams[ks]
            at = labels.index(ks)
            before = points[j - 1] if j else (streams[labels[at - 1]][0][0] if at else start)
            theta = points[j] - 0.05 * (points[j] - before) + rng.normal(0.0, 1e-6, NM)
            v = 0.9 * speeds[j] + rng.normal(0.0, 1e-5, NM)
        elif ks in streams and j >= PLAN_POINTS:  # past the stream's end: braked as the contract says
            points, speeds = streams[ks]
            theta, v = safety.brake_ticks(points[-1], speeds[-1], pair.py.brake_decel, pair.py.config.dt_s,
                                          j - PLAN_POINTS + 1)
        elif labels:  # no such point: where the last command leads
            points, speeds = streams[labels[-1]]
            theta, v = points[0] + rng.normal(0.0, 1e-6, NM), speeds[0].copy()
        else:
            theta, v = start.copy(), np.zeros(NM)
        valid = True
        if measure is not None:
            theta, v, valid = measure(k, theta.copy(), v.copy())
        tau = rng.uniform(-0.5, 0.5, NT)
        r = pair.step(k, theta, v, tau, valid=valid, applied_step=ks, applied_point=j)
        if r.command_valid:
            labels.append(r.cmd_step)
            streams[r.cmd_step] = (r.stream_theta_rad.copy(), r.stream_theta_dot_rad_s.copy())
    return labels


class NativeController:
    """The native controller of ``config`` alone, with the part of MpcController's interface the
    reliability tests use: ``step(theta, theta_dot)`` (lock-step: each measurement answers the last
    command, as the echo says), ``reset()``, ``xi``, ``config``, ``bounds``, ``n``. A step's result
    has ``command`` (theta_rad, theta_dot_rad_s, theta_ddot_rad_s2), ``status``, ``xi``, ``s0``,
    ``solver_success``, ``solver_return``, ``timings`` (linearization_s, solver_s, total_s)."""

    def __init__(self, lib, config: MpcConfig, supervisor: SupervisorConfig = SupervisorConfig()):
        self.lib, self.config, self.supervisor = lib, config, supervisor
        self.bounds = safety.MotionBounds.from_config(config)
        self.n = config.horizon
        posture = mpc_build.configured_posture_table(config) if config.posture_weight > 0.0 else np.zeros((2, NM))
        self.cfg = native_config(config, supervisor, posture)
        self.model = NmTorqueModel()
        err = ctypes.create_string_buffer(1024)
        lib.nm_torque_load(str(MODEL_FILE).encode(), ctypes.byref(self.model), err, 1024)
        assert self.model.w and not err.value, err.value
        self.c = None
        self.reset()

    def reset(self) -> None:
        if self.c is not None:
            self.lib.nm_controller_free(self.c)
        err = ctypes.create_string_buffer(1024)
        self.c = self.lib.nm_controller_create(ctypes.byref(self.cfg), ctypes.byref(self.model), err, 1024)
        assert self.c, err.value
        self.k, self.last_step, self.xi = 0, -1, 0.0

    def close(self) -> None:
        self.lib.nm_controller_free(self.c)
        self.lib.nm_torque_free(ctypes.byref(self.model))

    def step(self, theta, theta_dot, tau=(0.0,) * NT):
        from types import SimpleNamespace

        inp = NmStepInput()
        _fill(inp.theta, theta)
        _fill(inp.theta_dot, theta_dot)
        _fill(inp.tau, tau)
        inp.state_valid, inp.applied_step, inp.applied_point, inp.step_index = 1, self.last_step, 0, self.k
        out = NmStepResult()
        self.lib.nm_controller_step(self.c, ctypes.byref(inp), ctypes.byref(out))
        self.k += 1
        if out.command_valid:
            self.last_step = out.cmd_step
        self.xi = out.xi
        c = out.command
        command = SimpleNamespace(theta_rad=np.array(c.theta[:]), theta_dot_rad_s=np.array(c.theta_dot[:]),
                                  theta_ddot_rad_s2=np.array(c.theta_ddot[:]))
        return SimpleNamespace(command=command, status=MpcStatus(out.status), xi=out.xi, s0=out.s0,
                               solver_success=out.status <= MpcStatus.BOUND_REPAIRED,
                               solver_return=(out.solver_return or b"").decode(),
                               timings=SimpleNamespace(linearization_s=out.linearization_s, solver_s=out.solver_s,
                                                       total_s=out.total_s))
