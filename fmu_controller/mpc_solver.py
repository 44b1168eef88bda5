"""Solvers for the condensed MPC problem: casadi conic QP backends and the ipopt NLP reference.

A backend is any object with ``solve(data, x0, lam_x0, lam_a0) -> QpSolution`` (see
:class:`QpBackend`), so tests can inject one that fails or returns garbage. The casadi backends
are built once for the fixed sparsity of the QP-data function and silenced (qpOASES prints its
banner from C at construction, so construction runs with the C stdout redirected).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from dataclasses import dataclass
from typing import Any, Iterator, Protocol

import numpy as np

from fmu_controller.errors import MpcBuildError
from fmu_controller.mpc_config import QP_BACKENDS

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class QpSolution:
    """A solver's answer: primal x (nz,), duals lam_x (nz,), lam_a (rows,), its verdict and iterations."""

    x: np.ndarray
    lam_x: np.ndarray
    lam_a: np.ndarray
    success: bool
    return_status: str
    iterations: int


class QpBackend(Protocol):
    """What the controller needs from a QP solver."""

    def solve(self, data: dict[str, Any], x0: np.ndarray, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        """Solve min ½x'Hx + g'x s.t. lbx <= x <= ubx, lba <= Ax <= uba; data holds casadi DMs
        h, g, a, lba, uba, lbx, ubx. Must not raise on a numerical failure (return success=False)."""


@contextlib.contextmanager
def quiet_c_stdout() -> Iterator[None]:
    """Redirect the process's C-level stdout to /dev/null for the block (solver banners)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (e.g. captured): nothing to hide
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _plugin_options(name: str, max_iter: int) -> dict[str, Any]:
    """Silenced, accurate options per plugin; error_on_fail off so failure is a status."""
    if name == "qpoases":
        return {"printLevel": "none", "error_on_fail": False, "nWSR": max_iter}
    if name == "osqp":
        return {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True,
                         "max_iter": 20 * max_iter}, "warm_start_primal": True, "warm_start_dual": True,
                "error_on_fail": False}
    if name == "daqp":
        return {"error_on_fail": False}
    if name == "qrqp":
        return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
                "max_iter": max_iter}
    if name == "proxqp":
        return {"proxqp": {"verbose": False, "eps_abs": 1e-9, "max_iter": max_iter}, "warm_start_primal": True,
                "warm_start_dual": True, "error_on_fail": False}
    raise MpcBuildError(f"backend: expected one of {list(QP_BACKENDS)}, got {name!r}")


class CasadiQp:
    """A casadi conic solver for fixed H and A sparsities."""

    def __init__(self, name: str, h_sparsity: Any, a_sparsity: Any, *, max_iter: int = 1000) -> None:
        import casadi as ca

        self.name = name
        self._args = (name, h_sparsity, a_sparsity, max_iter)
        try:
            with quiet_c_stdout():
                self._solver = ca.conic("mpc_qp", name, {"h": h_sparsity, "a": a_sparsity},
                                        _plugin_options(name, max_iter))
        except RuntimeError as exc:
            raise MpcBuildError(f"backend {name!r}: casadi could not build the solver: {exc}") from exc

    def rebuild(self) -> None:
        """Drop the solver's internal (hot-start) state, e.g. after a failure."""
        self.__init__(self._args[0], self._args[1], self._args[2], max_iter=self._args[3])

    def solve(self, data: dict[str, Any], x0: np.ndarray, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        try:
            out = self._solver(h=data["h"], g=data["g"], a=data["a"], lba=data["lba"], uba=data["uba"],
                               lbx=data["lbx"], ubx=data["ubx"], x0=x0, lam_x0=lam_x0, lam_a0=lam_a0)
        except RuntimeError as exc:  # casadi raises on some internal errors even with error_on_fail off
            log.warning("QP backend %s raised: %s", self.name, exc)
            return _failed(exc, x0, lam_a0)
        return _solution(out, out["lam_a"], self._solver.stats())


class IpoptNlp:
    """The full NLP (exact P and P_d) solved to convergence by ipopt, silenced."""

    def __init__(self, nlp: dict[str, Any], bounds: Any, *, max_iter: int = 200) -> None:
        import casadi as ca

        opts = {"print_time": False, "error_on_fail": False,
                "ipopt": {"print_level": 0, "sb": "yes", "max_iter": max_iter, "tol": 1e-10,
                          "acceptable_tol": 1e-8, "mu_strategy": "adaptive"}}
        try:
            with quiet_c_stdout():
                self._solver = ca.nlpsol("mpc_nlp", "ipopt", nlp, opts)
        except RuntimeError as exc:
            raise MpcBuildError(f"ipopt: casadi could not build the NLP solver: {exc}") from exc
        self._bounds = bounds

    def solve(self, p: np.ndarray, x0: np.ndarray, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        lba, uba, lbx, ubx = self._bounds(p)
        try:
            out = self._solver(x0=x0, p=p, lbg=lba, ubg=uba, lbx=lbx, ubx=ubx, lam_x0=lam_x0, lam_g0=lam_a0)
        except RuntimeError as exc:
            log.warning("ipopt raised: %s", exc)
            return _failed(exc, x0, lam_a0)
        return _solution(out, out["lam_g"], self._solver.stats())


def _solution(out: dict[str, Any], lam_a: Any, stats: dict[str, Any]) -> QpSolution:
    """A casadi solver's answer and stats as a QpSolution (``lam_a``: the constraint multipliers)."""
    return QpSolution(x=np.array(out["x"]).ravel(), lam_x=np.array(out["lam_x"]).ravel(),
                      lam_a=np.array(lam_a).ravel(), success=bool(stats.get("success", False)),
                      return_status=str(stats.get("return_status", "")),
                      iterations=int(stats.get("iter_count", -1)))


def _failed(exc: Exception, x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
    """A solver that raised: an all-NaN answer the controller's checks turn into a fallback."""
    nan = np.full(x0.shape, np.nan)
    return QpSolution(x=nan, lam_x=nan, lam_a=np.full(lam_a0.shape, np.nan), success=False,
                      return_status=f"exception: {exc}", iterations=0)
