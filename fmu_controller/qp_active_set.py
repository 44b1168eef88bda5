"""A hot-started active-set solver for the MPC's QP, verified by its optimality conditions, with a fallback.

The QP of :mod:`fmu_controller.mpc_problem` has m = 6N "motion" variables y = (a, s), one scaled
slack per softened torque row, and two kinds of rows:

    hard rows     lc <= C y <= uc                       (positions, velocities, braking; y only)
    soft rows     D_up y − c_up·sig <= hi,  D_low y + c_low·sig >= lo,   sig >= 0,  cost ½ h·sig²

For a given y the optimal slack is sig = max(0, (D_up y − hi)/c_up, (lo − D_low y)/c_low), so the
slacks can be eliminated: a soft row that is above its bound adds ½ w (D y − t)² to the cost
(w = h/c²), one inside adds nothing. With the working set fixed (which y sit at a bound, which hard
rows are active, which soft rows are above / inside / below), the QP is one equality-constrained
least-squares problem on at most m free variables: one dense solve, no slack variables.

The working set is guessed from the warm-start duals (the previous step's, shifted), solved, and
checked against the Karush-Kuhn-Tucker conditions of the strictly convex QP: primal feasibility
of every bound and row, the sign of every active multiplier, and each soft row's state agreeing
with its value. The conditions are sufficient, so an answer that passes is *the* solution of the
QP, the same one any backend converges to. If it fails, the working set is updated from every
violated condition at once (a primal-dual active-set / semi-smooth Newton step) and solved
again, up to ``max_iter`` times; a singular system, a repeated working set or the iteration limit
hands the QP to the fallback backend (a casadi conic plugin), unchanged.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from fmu_controller.errors import MpcBuildError
from fmu_controller.mpc_solver import QpBackend, QpSolution

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class QpBlocks:
    """Where the blocks sit in the QP: m motion variables first, then one slack per soft row;
    rows: n_hard hard rows, then n_soft upper soft rows, then n_soft lower soft rows."""

    m: int
    n_hard: int
    n_soft: int

    @property
    def nz(self) -> int:
        return self.m + self.n_soft

    @property
    def rows(self) -> int:
        return self.n_hard + 2 * self.n_soft


def check_structure(blocks: QpBlocks, h_sparsity: Any, a_sparsity: Any) -> None:
    """Raise MpcBuildError unless the casadi sparsities have the slack structure the solver assumes.

    H: no coupling between y and the slacks, the slack block diagonal. A: the slack columns only
    in their own upper and lower soft row; hard rows never touch a slack.
    """
    b = blocks
    h = np.zeros((h_sparsity.size1(), h_sparsity.size2()), dtype=bool)
    rows, cols = h_sparsity.get_triplet()
    h[rows, cols] = True
    a = np.zeros((a_sparsity.size1(), a_sparsity.size2()), dtype=bool)
    rows, cols = a_sparsity.get_triplet()
    a[rows, cols] = True
    if h.shape != (b.nz, b.nz) or a.shape != (b.rows, b.nz):
        raise MpcBuildError(f"active-set QP: expected H {b.nz}x{b.nz} and A {b.rows}x{b.nz}, got {h.shape}, {a.shape}")
    sig = h[b.m:, b.m:]
    if h[:b.m, b.m:].any() or h[b.m:, :b.m].any() or (sig & ~np.eye(b.n_soft, dtype=bool)).any():
        raise MpcBuildError("active-set QP: expected the slack block of H diagonal and uncoupled")
    eye = np.eye(b.n_soft, dtype=bool)
    if a[:b.n_hard, b.m:].any() or (a[b.n_hard:b.n_hard + b.n_soft, b.m:] != eye).any() \
            or (a[b.n_hard + b.n_soft:, b.m:] != eye).any():
        raise MpcBuildError("active-set QP: expected each slack in exactly its own two soft rows")


class ActiveSetQp:
    """QpBackend: hot-started, KKT-verified active-set solve with ``fallback`` behind it.

    ``data`` passed to :meth:`solve` holds h (nz, nz), g, a (rows, nz), lba, uba, lbx, ubx as
    numpy arrays or casadi DMs (the fallback receives them unchanged). ``stats`` counts solves answered here and those handed to the fallback.
    """

    def __init__(self, blocks: QpBlocks, fallback: QpBackend, *, max_iter: int = 8, tol: float = 1e-9) -> None:
        self.blocks = blocks
        self.fallback = fallback
        self.name = f"active-set+{getattr(fallback, 'name', 'fallback')}"
        self.max_iter = max_iter
        self.tol = tol
        self.stats = {"fast": 0, "fallback": 0}

    def rebuild(self) -> None:
        """Drop the fallback's hot-start state (the controller calls this after a failure)."""
        if hasattr(self.fallback, "rebuild"):
            self.fallback.rebuild()

    def solve(self, data: dict[str, Any], x0: np.ndarray, lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution:
        try:
            sol = self._solve(data, lam_x0, lam_a0)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            log.debug("active-set QP: %s; using the fallback", exc)
            sol = None
        if sol is not None:
            self.stats["fast"] += 1
            return sol
        self.stats["fallback"] += 1
        return self.fallback.solve(data, x0, lam_x0, lam_a0)

    # --- the method -----------------------------------------------------------------------------

    def _solve(self, data: dict[str, Any], lam_x0: np.ndarray, lam_a0: np.ndarray) -> QpSolution | None:
        b, tol = self.blocks, self.tol
        m, nh, ns = b.m, b.n_hard, b.n_soft
        h, g, a = _dense(data["h"]), _dense(data["g"]).ravel(), _dense(data["a"])
        lba, uba, lbx, ubx = (_dense(data[k]).ravel() for k in ("lba", "uba", "lbx", "ubx"))
        hy, gy = h[:m, :m], g[:m]
        ly, uy = lbx[:m], ubx[:m]
        c_mat, lc, uc = a[:nh, :m], lba[:nh], uba[:nh]
        up, low = slice(nh, nh + ns), slice(nh + ns, nh + 2 * ns)
        d_up, d_low = a[up, :m], a[low, :m]
        hi, lo = uba[up], lba[low]
        sig_idx = np.arange(ns)
        c_up, c_low = -a[up, m:][sig_idx, sig_idx], a[low, m:][sig_idx, sig_idx]
        h_sig = np.diag(h[m:, m:])
        if (np.any(g[m:] != 0.0) or np.any(h_sig <= 0.0) or np.any(c_up <= 0.0) or np.any(c_low <= 0.0)
                or np.any(lba[up] > -np.inf) or np.any(uba[low] < np.inf) or np.any(lbx[m:] != 0.0)
                or np.any(ubx[m:] < np.inf)):
            return None  # not the slack structure this method eliminates
        w_up, w_low = h_sig / (c_up * c_up), h_sig / (c_low * c_low)
        scale = 1.0 + float(np.max(np.abs(gy)))

        # Working set from the warm-start duals (casadi: > 0 upper bound active, < 0 lower).
        yb = np.sign(lam_x0[:m]).astype(np.int8)
        hr = np.sign(lam_a0[:nh]).astype(np.int8)
        hr[(hr < 0) & ~np.isfinite(lc)] = 0
        hr[(hr > 0) & ~np.isfinite(uc)] = 0
        yb[(yb < 0) & ~np.isfinite(ly)] = 0
        yb[(yb > 0) & ~np.isfinite(uy)] = 0
        sr = np.where(lam_a0[up] > 0.0, 1, np.where(lam_a0[low] < 0.0, -1, 0)).astype(np.int8)
        seen: set[bytes] = set()
        for it in range(1, self.max_iter + 1):
            key = yb.tobytes() + hr.tobytes() + sr.tobytes()
            if key in seen:
                return None  # cycling
            seen.add(key)
            su, sl = sr > 0, sr < 0
            ds = np.vstack([d_up[su], d_low[sl]])
            ws = np.concatenate([w_up[su], w_low[sl]])
            ts = np.concatenate([hi[su], lo[sl]])
            ht = hy + ds.T @ (ws[:, None] * ds)
            gt = gy - ds.T @ (ws * ts)
            fixed = yb != 0
            free = ~fixed
            y = np.where(yb < 0, ly, np.where(yb > 0, uy, 0.0))
            act = hr != 0
            cw = c_mat[act]
            bw = np.where(hr[act] < 0, lc[act], uc[act])
            nf, na = int(free.sum()), int(act.sum())
            kkt = np.zeros((nf + na, nf + na))
            kkt[:nf, :nf] = ht[np.ix_(free, free)]
            kkt[:nf, nf:] = cw[:, free].T
            kkt[nf:, :nf] = cw[:, free]
            rhs = np.concatenate([-gt[free] - ht[np.ix_(free, fixed)] @ y[fixed], bw - cw[:, fixed] @ y[fixed]])
            sol = np.linalg.solve(kkt, rhs)
            if not np.all(np.isfinite(sol)):
                return None
            y[free] = sol[:nf]
            nu = sol[nf:]
            grad = ht @ y + gt + cw.T @ nu
            lam_y = np.where(fixed, -grad, 0.0)
            cy = c_mat @ y
            u_val, l_val = d_up @ y - hi, lo - d_low @ y
            # Every Karush-Kuhn-Tucker condition, each with the working-set change that repairs it.
            new_yb = yb.copy()
            new_yb[free & (y < ly - tol)] = -1
            new_yb[free & (y > uy + tol)] = 1
            new_yb[(yb < 0) & (lam_y > tol * scale)] = 0
            new_yb[(yb > 0) & (lam_y < -tol * scale)] = 0
            new_hr = hr.copy()
            new_hr[~act & (cy < lc - tol)] = -1
            new_hr[~act & (cy > uc + tol)] = 1
            nu_full = np.zeros(nh)
            nu_full[act] = nu
            new_hr[(hr < 0) & (nu_full > tol * scale)] = 0
            new_hr[(hr > 0) & (nu_full < -tol * scale)] = 0
            soft_ok = np.where(sr > 0, u_val >= -tol, np.where(sr < 0, l_val >= -tol,
                                                                  (u_val <= tol) & (l_val <= tol)))
            new_sr = np.where(u_val > 0.0, 1, np.where(l_val > 0.0, -1, 0)).astype(np.int8)
            new_sr = np.where(soft_ok, sr, new_sr).astype(np.int8)
            if (np.array_equal(new_yb, yb) and np.array_equal(new_hr, hr) and np.array_equal(new_sr, sr)):
                sig = np.maximum(0.0, np.maximum(u_val / c_up, l_val / c_low))
                lam_a = np.zeros(b.rows)
                lam_a[:nh] = nu_full
                lam_a[up] = np.where(sr > 0, h_sig * sig / c_up, 0.0)
                lam_a[low] = np.where(sr < 0, -h_sig * sig / c_low, 0.0)
                return QpSolution(x=np.concatenate([y, sig]), lam_x=np.concatenate([lam_y, np.zeros(ns)]),
                                  lam_a=lam_a, success=True, return_status="active-set: KKT verified",
                                  iterations=it)
            yb, hr, sr = new_yb, new_hr, new_sr
        return None


def _dense(value: Any) -> np.ndarray:
    """A numpy array from a numpy array or a casadi DM (sparse DMs are densified)."""
    if isinstance(value, np.ndarray):
        return value
    return np.asarray(value.full())
