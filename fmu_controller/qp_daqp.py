"""QP backend "daqp": the DAQP dual active-set solver called directly on the dense, slack-free QP.

The casadi ``daqp`` plugin solves the full QP (6N motion variables plus 6N slacks, 26N rows):
DAQP's setup transforms every row with the inverse Cholesky factor of H, O(rows·nz²), and that
dominates (measured ≈ 1.6 ms per step). Here DAQP sees the QP of :mod:`fmu_controller.qp_dense`
instead: 6N variables and only the rows that can matter (≈ 60 µs per solve, measured).

Two reductions, both exact:

- Screening: a hard row whose range over the variable box lb <= y <= ub lies inside its bounds
  cannot be violated by any y in the box, so it is left out (the answer is clipped to the box).
  With the usual bounds most position, velocity and braking rows are far from active.
- Slacks: each torque row i has the cost ½ w_i dist(D_i y, [lo_i, hi_i])² instead of a slack
  variable. For a guessed set S of rows above (or below) their interval that cost is a plain
  quadratic, ½ w_i (D_i y − t_i)² added to H and g, and the rows outside S cost nothing. The
  guess is right when every row in S is beyond its bound on its side and every other row is
  inside its interval; then the answer satisfies the Karush-Kuhn-Tucker conditions of the slack
  QP, which is strictly convex: it is its unique solution. S starts from the warm-start duals
  (usually right at once) and is corrected from every wrong row at once (a semi-smooth Newton
  step), up to ``soft_iterations`` guesses. The torque rows are never hard rows for DAQP: a
  torque bound that cannot be met would make that QP infeasible, where the slack QP is not.

A failure (DAQP's exit flag, a non-converging guess, a singular H) is a ``success=False``
answer, never an exception. Answers are returned in the full QP's layout (x with the scaled
slacks, casadi's multiplier signs: > 0 at an upper bound), so the controller's checks, warm
starts and fallbacks treat every backend alike.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from fmu_controller.mpc_problem import NT, SIGMA_SCALE
from fmu_controller.mpc_solver import QpSolution
from fmu_controller.qp_dense import DenseQp, from_full_data

log = logging.getLogger(__name__)

#: DAQP constraint-sense bits (daqp/include/constants.h): in the working set, at the upper bound.
_ACTIVE, _UPPER = 1, 2
#: DAQP exit flag of an optimal solution (2 is "soft optimal", which this backend never asks for).
_OPTIMAL = 1
#: DAQP's infinity (DAQP_INF): bounds at or beyond it are absent.
_DAQP_INF = 1e30


class DaqpQp:
    """QpBackend on DAQP for horizon ``n``; :meth:`solve_dense` is the controller's fast path.

    ``max_iter``: DAQP's iteration limit per solve; ``soft_iterations``: guesses of the set of
    violated torque rows; ``primal_tol``: DAQP's primal feasibility tolerance (row units: rad,
    rad/s, mN·m), well below the controller's ``feasibility_tol``. H must be positive definite
    (DAQP factorises it; a semidefinite H fails, or with its proximal iterations converged to
    ~1e-4 relative cost in 170 µs or to 1e-9 in 14 ms, measured). Raises ImportError naming the
    package if daqp is not installed.
    """

    name = "daqp"

    def __init__(self, n: int, *, max_iter: int = 1000, soft_iterations: int = 12, primal_tol: float = 1e-9) -> None:
        try:
            import daqp
        except ImportError as exc:
            raise ImportError("backend 'daqp': the daqp package is missing (pip install daqp==0.11.0)") from exc
        self._daqp = daqp
        self.n = n
        self.m = 6 * n
        self.n_soft = NT * n
        self.max_iter = max_iter
        self.soft_iterations = soft_iterations
        self.primal_tol = primal_tol
        self._screen_key: bytes | None = None
        self._screen_rows: np.ndarray | None = None
        self._ranges: tuple[np.ndarray, np.ndarray] | None = None
        self._no_rows = np.zeros((0, self.m))
        self._zero_soft = np.zeros(self.n_soft)
        self._zero_soft.setflags(write=False)
        self._no_side = np.zeros(self.n_soft, dtype=np.int8)
        self._no_side.setflags(write=False)
        self.stats = {"solves": 0, "daqp_calls": 0, "failures": 0}

    # --- the generic interface (full QP data, e.g. from the casadi QP-data function) -------------

    def solve(self, data: dict[str, Any], x0: np.ndarray, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        try:
            qp = from_full_data(data, self.n)
        except ValueError as exc:
            return _failed(f"daqp: {exc}", self.m + self.n_soft, lam_a0.shape[0])
        return self.solve_dense(qp, lam_x0, lam_a0)

    # --- the fast path ----------------------------------------------------------------------------

    def solve_dense(self, qp: DenseQp, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        """Solve ``qp``; ``lam_x0`` (m + ns,) and ``lam_a0`` (rows of the full QP,) warm-start it."""
        self.stats["solves"] += 1
        m, ns = self.m, self.n_soft
        nh = qp.a_hard.shape[0]
        rows = nh + 2 * ns
        try:
            sol = self._solve(qp, lam_x0, lam_a0)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            sol = _failed(f"daqp: {type(exc).__name__}: {exc}", m + ns, rows)
        if not sol.success:
            self.stats["failures"] += 1
        return sol

    def _kept_hard_rows(self, qp: DenseQp) -> np.ndarray:
        """Indices of the hard rows that some y in the box could violate (the others are left out)."""
        key = qp.lb.tobytes() + qp.ub.tobytes()
        if qp.a_hard is not self._screen_rows or key != self._screen_key:  # once per controller
            pos, neg = np.maximum(qp.a_hard, 0.0), np.minimum(qp.a_hard, 0.0)
            lo = pos @ qp.lb + neg @ qp.ub
            hi = pos @ qp.ub + neg @ qp.lb
            # Rounding of the row products: a relative margin, so a row at its bound is kept.
            slack = 1e-9 * (np.abs(qp.a_hard) @ np.maximum(np.abs(qp.lb), np.abs(qp.ub)) + 1.0)
            self._ranges = (lo - slack, hi + slack)
            self._screen_key, self._screen_rows = key, qp.a_hard
        lo, hi = self._ranges
        return np.flatnonzero((lo < qp.lb_hard) | (hi > qp.ub_hard))

    def _solve(self, qp: DenseQp, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        # Written for few numpy calls: each costs 1-5 µs on this machine whatever the size, which
        # made the bookkeeping around DAQP cost more than DAQP itself.
        m, ns = self.m, self.n_soft
        nh = qp.a_hard.shape[0]
        # Non-finite pieces show up in the gradient (every piece enters it) and a non-finite H in
        # DAQP's answer; the controller checks every answer against the true constraints anyway.
        if not math.isfinite(float(qp.g.sum())):
            return _failed("daqp: non-finite QP data", m + ns, nh + 2 * ns)
        kept, a_kept, bu, bl = self._hard_rows(qp)
        # Warm start (casadi signs: > 0 upper bound active, < 0 lower).
        sense = _sense(lam_x0[:m] if not kept.size else np.concatenate([lam_x0[:m], lam_a0[kept]]))
        soft_duals = lam_a0[nh:nh + 2 * ns]
        if soft_duals.any():
            side = ((soft_duals[:ns] > 0.0).view(np.int8) - (soft_duals[ns:] < 0.0).view(np.int8))
        else:  # the usual warm start: no torque row was beyond its bound (never written below)
            side = self._no_side
        seen: set[bytes] = set()
        tol = self.primal_tol
        for _ in range(self.soft_iterations):
            key = side.tobytes()
            if key in seen:
                return _failed("daqp: the set of violated torque rows cycles", m + ns, nh + 2 * ns)
            seen.add(key)
            n_in_s = int(np.count_nonzero(side))
            if n_in_s:
                in_s = side != 0
                target = np.where(side > 0, qp.hi_soft, qp.lo_soft)[in_s]
                d_s, w_s = qp.a_soft[in_s], qp.w_soft[in_s]
                h = qp.h + d_s.T @ (w_s[:, None] * d_s)
                g = qp.g - d_s.T @ (w_s * target)
            else:
                h, g = qp.h, qp.g
            self.stats["daqp_calls"] += 1
            y, _, flag, info = self._daqp.solve(h, g, a_kept, bu, bl, sense, primal_tol=tol, iter_limit=self.max_iter)
            if flag != _OPTIMAL or not math.isfinite(float(y.sum())):
                return _failed(f"daqp: exit flag {flag}", m + ns, nh + 2 * ns, iterations=info.get("iterations", 0))
            lam = info["lam"]
            d = qp.a_soft @ y
            above, below = d - qp.hi_soft, qp.lo_soft - d
            if n_in_s == 0 and above.max() <= tol and below.max() <= tol:
                new_side = side  # the usual step: no torque row beyond its bound, none guessed
            else:
                # The side every row is on now; a row of S within tol of its bound stays (its slack
                # ~ 0 either way), so rounding at the kink cannot make the guess flip back and forth.
                new_side = (above > tol).view(np.int8) - (below > tol).view(np.int8)
                keep = ((side > 0) & (above >= -tol)) | ((side < 0) & (below >= -tol))
                new_side[keep] = side[keep]
            if new_side is side or np.array_equal(new_side, side):
                return self._solution(qp, y, lam, kept, side, n_in_s, above, below, info)
            side = new_side
            sense = _sense(lam)
        return _failed(f"daqp: no consistent set of violated torque rows in {self.soft_iterations} guesses",
                       m + ns, nh + 2 * ns)

    def _hard_rows(self, qp: DenseQp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(kept row indices, their rows, upper and lower bounds of box and kept rows) for DAQP."""
        kept = self._kept_hard_rows(qp)
        if not kept.size:
            return kept, self._no_rows, qp.ub, qp.lb
        # DAQP takes a missing bound as +-DAQP_INF; an IEEE inf turns its arithmetic into NaN.
        bu = np.concatenate([qp.ub, np.minimum(qp.ub_hard[kept], _DAQP_INF)])
        bl = np.concatenate([qp.lb, np.maximum(qp.lb_hard[kept], -_DAQP_INF)])
        return kept, qp.a_hard[kept], bu, bl

    def _solution(self, qp: DenseQp, y: np.ndarray, lam: np.ndarray, kept: np.ndarray, side: np.ndarray,
                  n_in_s: int, above: np.ndarray, below: np.ndarray, info: dict) -> QpSolution:
        """The answer once the guessed set of violated torque rows is consistent: y clipped to the
        box, the slacks of the rows in that set, and casadi-signed multipliers of the full QP."""
        m, ns = self.m, self.n_soft
        nh = qp.a_hard.shape[0]
        y = np.minimum(np.maximum(y, qp.lb), qp.ub)  # screened rows hold for every y in the box
        lam_a = np.zeros(nh + 2 * ns)
        if kept.size:
            lam_a[kept] = lam[m:]
        if n_in_s:
            sigma = np.maximum(0.0, np.maximum(above, below))
            lam_a[nh:nh + ns] = np.where(side > 0, qp.w_soft * sigma, 0.0)
            lam_a[nh + ns:] = np.where(side < 0, -qp.w_soft * sigma, 0.0)
            scaled_sigma = sigma / SIGMA_SCALE
        else:
            scaled_sigma = self._zero_soft
        return QpSolution(x=np.concatenate([y, scaled_sigma]),
                          lam_x=np.concatenate([lam[:m], self._zero_soft]), lam_a=lam_a, success=True,
                          return_status=f"daqp: optimal ({kept.size} of {nh} hard rows, "
                                        f"{n_in_s} torque rows beyond their bounds)",
                          iterations=int(info.get("iterations", 0)))


def _sense(lam: np.ndarray) -> np.ndarray:
    """DAQP working-set flags from casadi-signed multipliers (active; active at the upper bound)."""
    out = (lam > 0.0).astype(np.int32)
    out *= _ACTIVE | _UPPER
    out += lam < 0.0  # _ACTIVE
    return out


def _failed(status: str, nz: int, rows: int, *, iterations: int = 0) -> QpSolution:
    nan = np.full(nz, np.nan)
    return QpSolution(x=nan, lam_x=nan.copy(), lam_a=np.full(rows, np.nan), success=False, return_status=status,
                      iterations=iterations)
