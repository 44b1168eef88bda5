"""How the controller solves one Gauss-Newton step: one solve path, chosen once from the config.

A solve path takes the step's parameter vector (:func:`~fmu_controller.mpc_problem.parameter_layout`)
and the warm start (linearization point z_bar, duals lam_x, lam_a), and returns the solver's
answer with two times: building the QP data (counted with the linearization) and solving it.

- :class:`DenseDaqpPath` (backend "daqp" with a positive definite Hessian): the compact QP pieces,
  compiled to C once per machine, assembled into the slack-free dense QP and solved by DAQP
  (:mod:`fmu_controller.qp_daqp`); a QP DAQP cannot answer goes to qpOASES on the full QP.
- :class:`FullQpPath` (any other backend, or one passed in by a caller): the full QP data from the
  casadi function, solved by the backend; a failed backend is rebuilt (its hot start must not
  start from the failure).
- :class:`NlpPath` (``solver_mode = "nlp"``): ipopt on the exact problem.

:func:`make_solve_path` is the one place that chooses.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from fmu_controller.blas_threads import SingleThreadedBlas
from fmu_controller.compiled_function import CompiledVectorFunction
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_nlp import NlpBuilder
from fmu_controller.mpc_full_qp import FullQpBuilder
from fmu_controller.mpc_problem import ProblemBuilder
from fmu_controller.mpc_solver import CasadiQp, IpoptNlp, QpBackend, QpSolution
from fmu_controller.qp_daqp import DaqpQp
from fmu_controller.qp_dense import DenseQp, DenseQpAssembler, to_full_data
from plant_models.paths.base import TipPath

log = logging.getLogger(__name__)

#: (z_bar (12N,), lam_x (12N,), lam_a (rows,)): the linearization point and the duals.
WarmStart = tuple[np.ndarray, np.ndarray, np.ndarray]
#: (seconds building the QP data, seconds solving).
SolveTimes = tuple[float, float]


@functools.lru_cache(maxsize=8)
def qp_data_function(n: int, dt: float) -> Any:
    """The casadi function of the full QP data (h, g, a, lba, uba, lbx, ubx) for horizon ``n``."""
    return FullQpBuilder(n, dt).qp_data_function()


@functools.lru_cache(maxsize=8)
def qp_parts_function(n: int, dt: float) -> Any:
    """The casadi function of the compact QP pieces (:func:`~fmu_controller.mpc_problem.qp_parts_layout`)."""
    return ProblemBuilder(n, dt, kinematics_calls=True).qp_parts_function()


def compiled_qp_parts(n: int, dt: float) -> CompiledVectorFunction:
    """:func:`qp_parts_function` compiled (from the bundle or the cache, else compiled now, with a
    message: :class:`~fmu_controller.compiled_function.CompiledVectorFunction`)."""
    return CompiledVectorFunction(qp_parts_function(n, dt), label=f"the QP pieces of horizon N = {n}")


@functools.lru_cache(maxsize=4)
def nlp_parts(n: int, dt: float, path: TipPath) -> dict:
    """The exact NLP of horizon ``n`` on ``path`` (:meth:`~fmu_controller.mpc_problem.ProblemBuilder.nlp`)."""
    return NlpBuilder(n, dt).nlp(path)


def full_qp_data(qp_data: Any, p: np.ndarray) -> dict[str, Any]:
    """The full QP data of parameters ``p`` as the dict a :class:`QpBackend` takes."""
    return dict(zip(("h", "g", "a", "lba", "uba", "lbx", "ubx"), qp_data(p)))


class SolvePath(Protocol):
    """One way of solving the step's QP (or NLP). ``backend``: the QP backend it calls, if any."""

    backend: Any

    def solve(self, p: np.ndarray, warm: WarmStart) -> tuple[QpSolution, SolveTimes]:
        """The answer for parameters ``p`` from ``warm``; never raises for a numerical failure."""

    def after_failure(self) -> None:
        """The step's answer was rejected (not merely late): drop any hot start built on it."""


class NlpPath:
    """ipopt on the exact NLP (the reference); nothing to rebuild after a failure."""

    backend = None

    def __init__(self, nlp: IpoptNlp) -> None:
        self.nlp = nlp

    def solve(self, p: np.ndarray, warm: WarmStart) -> tuple[QpSolution, SolveTimes]:
        t_sol = time.perf_counter()
        sol = self.nlp.solve(p, *warm)
        return sol, (0.0, time.perf_counter() - t_sol)

    def after_failure(self) -> None:
        pass


class FullQpPath:
    """The full QP data from the casadi function ``qp_data``, solved by ``backend``."""

    def __init__(self, qp_data: Any, backend: QpBackend) -> None:
        self.qp_data = qp_data
        self.backend = backend
        self._rebuild = getattr(backend, "rebuild", None)  # a stateless backend has nothing to drop

    def solve(self, p: np.ndarray, warm: WarmStart) -> tuple[QpSolution, SolveTimes]:
        t_data = time.perf_counter()
        data = full_qp_data(self.qp_data, p)
        t_sol = time.perf_counter()
        sol = self.backend.solve(data, *warm)
        return sol, (t_sol - t_data, time.perf_counter() - t_sol)

    def after_failure(self) -> None:
        if self._rebuild is not None:
            self._rebuild()


class DenseDaqpPath:
    """The compact QP pieces (compiled), the dense slack-free QP, DAQP; qpOASES on the full QP
    (put together from the dense one) for what DAQP cannot answer (e.g. a set of violated torque
    rows that does not settle). BLAS runs on one thread meanwhile (:mod:`fmu_controller.blas_threads`)."""

    def __init__(self, config: MpcConfig) -> None:
        n, dt = config.horizon, config.dt_s
        self.backend = DaqpQp(n, max_iter=config.qp_max_iter)
        self.parts = compiled_qp_parts(n, dt)
        c_up, c_low = config.braking_gains_s()
        self.assembler = DenseQpAssembler(n, dt, np.array(c_up), np.array(c_low))
        self._blas = SingleThreadedBlas()
        self._max_iter = config.qp_max_iter
        self._rescue: CasadiQp | None = None  # built at its first use

    def solve(self, p: np.ndarray, warm: WarmStart) -> tuple[QpSolution, SolveTimes]:
        with self._blas:
            t_data = time.perf_counter()
            qp = self.assembler.assemble(self.parts(p))
            t_sol = time.perf_counter()
            sol = self.backend.solve_dense(qp, warm[1], warm[2])
            if not sol.success:
                sol = self._rescue_solve(qp, warm, sol)
        return sol, (t_sol - t_data, time.perf_counter() - t_sol)

    def after_failure(self) -> None:
        pass  # DAQP keeps no state between solves; the rescue rebuilds itself

    def _rescue_solve(self, qp: DenseQp, warm: WarmStart, failed: QpSolution) -> QpSolution:
        log.debug("direct DAQP path failed (%s); solving with qpOASES", failed.return_status)
        data = to_full_data(qp)
        if self._rescue is None:
            import casadi as ca

            h_sp, a_sp = (ca.Sparsity.dense(*data[k].shape) for k in ("h", "a"))  # qpOASES works dense anyway
            self._rescue = CasadiQp("qpoases", h_sp, a_sp, max_iter=self._max_iter)
        sol = self._rescue.solve(data, *warm)
        if not sol.success:
            self._rescue.rebuild()  # its hot start must not start from the failure
        return replace(sol, return_status=f"{failed.return_status}; qpOASES: {sol.return_status}")


def make_solve_path(config: MpcConfig, *, qp_backend: QpBackend | None = None) -> SolvePath:
    """The solve path of ``config``; ``qp_backend`` (tests inject failures) replaces the configured
    QP backend, on the full QP data. Raises MpcBuildError if casadi cannot build a solver and
    ImportError (naming the package) if daqp is missing for backend "daqp"."""
    n, dt = config.horizon, config.dt_s
    if config.solver_mode == "nlp":
        parts = nlp_parts(n, dt, config.path)
        return NlpPath(IpoptNlp(parts["nlp"], parts["bounds"], max_iter=config.nlp_max_iter))
    if qp_backend is not None:
        return FullQpPath(qp_data_function(n, dt), qp_backend)
    # H >= diag(w_a, w_s) (every other term is a Gram matrix): positive definite when both
    # weights are. Otherwise it can be singular, which DAQP cannot take: qpOASES can.
    definite = min(config.w_a) > 0.0 and config.w_s > 0.0
    if config.backend == "daqp" and definite:
        return DenseDaqpPath(config)
    qp_data = qp_data_function(n, dt)
    name = config.backend
    if name == "daqp":
        name = "qpoases"
        log.info("backend daqp: w_a or w_s is zero, so the QP Hessian can be singular; qpOASES solves it")
    h_sp, a_sp = qp_data.sparsity_out("h"), qp_data.sparsity_out("a")
    return FullQpPath(qp_data, CasadiQp(name, h_sp, a_sp, max_iter=config.qp_max_iter))
