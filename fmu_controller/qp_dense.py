"""The MPC's QP as dense numpy arrays without slack variables, assembled from the small QP pieces.

Same problem as :meth:`~fmu_controller.mpc_problem.ProblemBuilder.qp_data_function`, in the
motion variables y = (a, s) only (m = 6N). Each softened torque row i carries its own slack
sigma_i >= 0 in both of its bounds (Gamma − sigma <= tau_max, Gamma + sigma >= tau_min) with cost
½ w_i sigma_i²; since tau_min < tau_max at most one side can be violated, so the optimal slack is
the distance of the row value to its interval and the QP in (y, sigma) is

    min ½ y'H y + g'y + Σ_i ½ w_i dist(D_i y, [lo_i, hi_i])²
    s.t. lb <= y <= ub,  lb_hard <= C y <= ub_hard.

C (positions, velocities, braking rows) is constant for a horizon and the config's braking gains;
H, g, D and the bounds come from the pieces of ``qp_parts_function``: H = R'R plus a sum of
Kronecker products of constant factors with 5×5 blocks, the rest as computed there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fmu_controller.mpc_problem import (BOUND_PIECES, NM, NT, ROW_GROUPS, SIGMA_SCALE, condensing_matrices,
                                         qp_parts_layout)


@dataclass
class DenseQp:
    """One step's QP in y (arrays owned by the assembler: valid until its next call).

    h (m, m), g (m,), lb/ub (m,); hard rows a_hard (nh, m) with lb_hard/ub_hard (nh,); soft
    rows a_soft (ns, m) with lo_soft/hi_soft (ns,) and slack weights w_soft (ns,).
    """

    h: np.ndarray
    g: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    a_hard: np.ndarray
    lb_hard: np.ndarray
    ub_hard: np.ndarray
    a_soft: np.ndarray
    lo_soft: np.ndarray
    hi_soft: np.ndarray
    w_soft: np.ndarray

    @property
    def m(self) -> int:
        return self.h.shape[0]


def hard_rows(n: int, dt: float, c_up: np.ndarray, c_low: np.ndarray) -> np.ndarray:
    """(4·5N, 6N) rows on y of the positions, velocities and the two braking rows (s columns zero)."""
    c_theta, c_v, _ = condensing_matrices(n, dt)
    eye = np.eye(NM)
    blocks = [np.kron(c_theta, eye), np.kron(c_v, eye), np.kron(c_theta, eye) + np.kron(c_v, np.diag(c_up)),
              np.kron(c_theta, eye) + np.kron(c_v, np.diag(c_low))]
    out = np.zeros((len(blocks) * NM * n, (NM + 1) * n))
    out[:, :NM * n] = np.vstack(blocks)
    return out


class DenseQpAssembler:
    """Turns the flat output of ``qp_parts_function`` into a :class:`DenseQp` (buffers reused).

    The gradient comes out of the parts function ready to use (a view into ``parts``). R, the
    torque rows D and the bounds are laid out here from their pieces, block by block with the
    operations the casadi expressions write (so the entries are the same numbers), and numpy
    spends several µs per call on this machine whatever the array size, so the rest is two
    products, H = R'R + sum_i kron(F_i, B_i), and their sum.
    """

    def __init__(self, n: int, dt: float, c_up: np.ndarray, c_low: np.ndarray) -> None:
        self.n = n
        self.m = (NM + 1) * n
        self._layout = qp_parts_layout(n)
        self.parts_size = self._layout.size
        self._h = np.zeros((self.m, self.m))
        self._bound: np.ndarray | None = None
        c_theta, c_v, _ = condensing_matrices(n, dt)
        # Kronecker factors of the five 5×5 blocks (see qp_parts_function), one column each.
        factors = [c_theta.T @ c_theta, c_theta.T @ c_v, c_v.T @ c_theta, c_v.T @ c_v, np.eye(n)]
        self._kron_factors = np.stack(factors).reshape(len(factors), n * n).T.copy()
        self.a_hard = hard_rows(n, dt, np.asarray(c_up, float), np.asarray(c_low, float))
        self.a_hard.setflags(write=False)
        # Stage k's blocks on a_j (and s_j) are nonzero for j <= k only: C_theta, C_v and C_xi are
        # lower triangular, with entries that depend on k - j alone.
        self._lower = (c_theta != 0.0)[:, None, :]
        self._c_theta4 = c_theta[:, None, :, None]
        self._r_jac = np.zeros((4 * n, self.m))
        self._a_soft = np.zeros((NT * n, self.m))
        na = NM * n
        self._r_a = self._r_jac[:3 * n, :na].reshape(n, 3, n, NM)  # views: (stage, row, input stage, motor)
        self._r_s = self._r_jac[:3 * n, na:].reshape(n, 3, n)
        self._r_speed = np.einsum("ii->i", self._r_jac[3 * n:, na:])  # the diagonal sqrt(Ws)·I, writable
        # D's block (k, j) is B[k - j] = C_theta[k - j, 0]·Mp + C_v[k - j, 0]·Mv (zero above the
        # diagonal): n blocks computed, then copied through a strided view of B padded with n - 1
        # zero blocks, which reads B[k - j] at (k, j). 40 µs at N = 30 where three masked
        # products over every (k, j) took 330 µs (measured).
        self._c_theta_d, self._c_v_d = c_theta[:, 0, None, None], c_v[:, 0, None, None]
        self._b_pad = np.zeros((2 * n - 1, NT, NM))
        self._b, self._b_v = self._b_pad[n - 1:], np.zeros((n, NT, NM))
        s0, s1, s2 = self._b_pad.strides
        self._b_toeplitz = np.lib.stride_tricks.as_strided(self._b, shape=(n, NT, n, NM), strides=(s0, s1, -s0, s2),
                                                           writeable=False)
        self._d_a = self._a_soft[:, :na].reshape(n, NT, n, NM)
        # The bounds (see _lay_out_bounds): of y, of the four hard row groups and of the torque
        # rows, with the step times k·dt of the condensed states.
        self._ks = (dt * np.arange(1, n + 1))[:, None]
        self._lb, self._ub = np.empty(self.m), np.empty(self.m)
        self._lb_hard, self._ub_hard = np.empty(4 * NM * n), np.empty(4 * NM * n)
        self._lo_soft, self._hi_soft = np.empty((n, NT)), np.empty((n, NT))
        self._lo4, self._hi4 = self._lb_hard.reshape(4, n, NM), self._ub_hard.reshape(4, n, NM)
        self._th_free, self._gamma0, self._brake = np.empty((n, NM)), np.empty((n, NT)), np.empty(NM)

    def part(self, parts: np.ndarray, name: str) -> np.ndarray:
        """The piece ``name`` of ``parts`` as a view of its numpy shape."""
        return self._layout.view(parts, name)

    def _bind(self, parts: np.ndarray) -> None:
        """Views of every piece into ``parts`` and the DenseQp over them, made once per buffer."""
        P = lambda name: self.part(parts, name)  # noqa: E731 - short accessor
        n, na = self.n, NM * self.n
        self._bound = parts
        self._jt4, self._ds3 = P("jt")[:, :, None, :], P("ds")[:, :, None]
        self._sqrt_w_s, self._mp, self._mv = P("sqrt_w_s"), P("mp"), P("mv")
        self._blocks = P("blocks")
        # The Kronecker sum comes out of its product as (stage, stage, motor, motor); reordered into
        # a contiguous (stage, motor, stage, motor) buffer first, the add into the a-block of H is
        # a plain 2-D one: 17 µs for the three steps instead of 22 through a transposed 4-D view
        # (measured).
        self._h_aa = self._h[:na, :na]
        self._kron = np.zeros((n * n, NM * NM))
        self._kron4 = self._kron.reshape(n, n, NM, NM).transpose(0, 2, 1, 3)
        self._kron_aa = np.zeros((n, NM, n, NM))
        self._kron_aa2 = self._kron_aa.reshape(na, na)
        self._state = {name: P(name) for name in ("theta0", "v0", "tau0", "mp_v0", *BOUND_PIECES)}
        self._qp = DenseQp(h=self._h, g=P("g"), lb=self._lb, ub=self._ub, a_hard=self.a_hard,
                           lb_hard=self._lb_hard, ub_hard=self._ub_hard, a_soft=self._a_soft,
                           lo_soft=self._lo_soft.reshape(-1), hi_soft=self._hi_soft.reshape(-1),
                           w_soft=np.tile(P("w_sigma"), n))  # config weights: constant

    def _lay_out_bounds(self) -> None:
        """The bounds from theta0, v0, tau0, Mp v0 and the config bounds, as the constraint
        expressions of mpc_problem's _quadratic_rest write them (stage-major, motor within): rows
        theta_k and v_k within their bounds, the braking rows theta_k + c v_k (one side each), the
        torque rows Gamma_k = tau0 + (Mp v0) k·dt + ... within [tau_min, tau_max], with the states
        theta_free = theta0 + v0 k·dt of zero input; a within [a_min, a_max], s within [0, 1]."""
        b, na, lo, hi = self._state, NM * self.n, self._lo4, self._hi4
        np.multiply(b["v0"], self._ks, out=self._th_free)
        np.add(b["theta0"], self._th_free, out=self._th_free)
        np.subtract(b["theta_min"], self._th_free, out=lo[0])
        np.subtract(b["theta_max"], self._th_free, out=hi[0])
        np.subtract(b["v_min"], b["v0"], out=lo[1])
        np.subtract(b["v_max"], b["v0"], out=hi[1])
        np.subtract(hi[0], np.multiply(b["c_up"], b["v0"], out=self._brake), out=hi[2])
        np.subtract(lo[0], np.multiply(b["c_low"], b["v0"], out=self._brake), out=lo[3])
        np.multiply(b["mp_v0"], self._ks, out=self._gamma0)
        np.add(b["tau0"], self._gamma0, out=self._gamma0)
        np.subtract(b["tau_min"], self._gamma0, out=self._lo_soft)
        np.subtract(b["tau_max"], self._gamma0, out=self._hi_soft)
        lo[2], hi[3] = -np.inf, np.inf  # the braking rows bound one side only
        self._lb[:na].reshape(self.n, NM)[:] = b["a_min"]
        self._ub[:na].reshape(self.n, NM)[:] = b["a_max"]
        self._lb[na:], self._ub[na:] = 0.0, 1.0

    def _lay_out(self) -> None:
        """R and D from their stage pieces: C_theta[k, j]·Jt_k, −ds_k (C_xi is 1 below the
        diagonal), sqrt(Ws) on the diagonal, C_theta[k, j]·Mp + C_v[k, j]·Mv."""
        np.multiply(self._c_theta4, self._jt4, out=self._r_a)
        # Above the diagonal that product is 0·Jt, -0.0 where Jt < 0; adding +0.0 makes it the
        # +0.0 of casadi's structural zeros and changes no other entry (x + 0.0 = x).
        np.add(self._r_a, 0.0, out=self._r_a)
        np.negative(self._ds3, out=self._r_s, where=self._lower)
        self._r_speed[:] = self._sqrt_w_s
        np.multiply(self._c_theta_d, self._mp, out=self._b)
        np.multiply(self._c_v_d, self._mv, out=self._b_v)
        np.add(self._b, self._b_v, out=self._b)
        np.copyto(self._d_a, self._b_toeplitz)

    def assemble(self, parts: np.ndarray) -> DenseQp:
        """The QP of the pieces ``parts`` (the output of ``qp_parts_function``).

        The result views ``parts`` and the assembler's own buffers: it is valid until the next
        call or until ``parts`` changes. A controller passes the same output buffer every step,
        so the views are made once.
        """
        if parts is not self._bound:
            if parts.shape != (self.parts_size,):
                raise ValueError(f"parts: expected shape ({self.parts_size},), got {parts.shape}")
            self._bind(parts)
        self._lay_out()
        self._lay_out_bounds()
        np.matmul(self._r_jac.T, self._r_jac, out=self._h)
        np.matmul(self._kron_factors, self._blocks, out=self._kron)
        np.copyto(self._kron_aa, self._kron4)
        self._h_aa += self._kron_aa2
        return self._qp


def from_full_data(data: dict, n: int) -> DenseQp:
    """The :class:`DenseQp` of full QP data (h, g, a, lba, uba, lbx, ubx as DMs or arrays) of horizon n.

    For the backends that receive the full QP (the generic solver interface). Raises ValueError
    unless the slack columns are the structure :mod:`fmu_controller.mpc_problem` builds.
    """
    def dense(v):
        return np.asarray(v if isinstance(v, np.ndarray) else v.full(), dtype=float)

    m, nh, ns = (NM + 1) * n, (len(ROW_GROUPS) - 2) * NM * n, NT * n
    h, a = dense(data["h"]), dense(data["a"])
    g, lba, uba, lbx, ubx = (dense(data[k]).ravel() for k in ("g", "lba", "uba", "lbx", "ubx"))
    if h.shape != (m + ns, m + ns) or a.shape != (nh + 2 * ns, m + ns):
        raise ValueError(f"QP data: expected h {m + ns}x{m + ns} and a {nh + 2 * ns}x{m + ns}, got {h.shape}, {a.shape}")
    w_soft = np.diag(h[m:, m:]) / SIGMA_SCALE ** 2
    soft_up, soft_low = a[nh:nh + ns, m:], a[nh + ns:, m:]
    if (np.any(h[:m, m:] != 0.0) or np.any(g[m:] != 0.0) or not np.allclose(soft_up, -SIGMA_SCALE * np.eye(ns))
            or not np.allclose(soft_low, SIGMA_SCALE * np.eye(ns)) or np.any(a[:nh, m:] != 0.0)
            or np.any(w_soft <= 0.0)):
        raise ValueError("QP data: expected each slack alone in its two soft rows, uncoupled in h")
    c = np.ascontiguousarray  # solvers read the buffers as row-major
    return DenseQp(h=c(h[:m, :m]), g=c(g[:m]), lb=c(lbx[:m]), ub=c(ubx[:m]), a_hard=c(a[:nh, :m]),
                   lb_hard=c(lba[:nh]), ub_hard=c(uba[:nh]), a_soft=c(a[nh:nh + ns, :m]), lo_soft=c(lba[nh + ns:]),
                   hi_soft=c(uba[nh:nh + ns]), w_soft=w_soft)


def to_full_data(qp: DenseQp) -> dict[str, np.ndarray]:
    """The full QP data (h, g, a, lba, uba, lbx, ubx, dense) of ``qp``: the slacks put back as
    variables, in the layout of :meth:`~fmu_controller.mpc_problem.ProblemBuilder.qp_data_function`
    (:func:`from_full_data` is its inverse). For a backend that takes the full QP (the qpOASES
    rescue of the DAQP path), without building that casadi function, whose size grows with N³."""
    m, nh, ns = qp.m, qp.a_hard.shape[0], qp.w_soft.shape[0]
    h = np.zeros((m + ns, m + ns))
    h[:m, :m] = qp.h
    h[m:, m:] = np.diag(qp.w_soft * SIGMA_SCALE ** 2)
    a = np.zeros((nh + 2 * ns, m + ns))
    a[:nh, :m] = qp.a_hard
    a[nh:nh + ns, :m] = a[nh + ns:, :m] = qp.a_soft
    a[nh:nh + ns, m:] = -SIGMA_SCALE * np.eye(ns)
    a[nh + ns:, m:] = SIGMA_SCALE * np.eye(ns)
    inf = np.full(ns, np.inf)
    return {"h": h, "g": np.concatenate([qp.g, np.zeros(ns)]), "a": a,
            "lba": np.concatenate([qp.lb_hard, -inf, qp.lo_soft]), "uba": np.concatenate([qp.ub_hard, qp.hi_soft, inf]),
            "lbx": np.concatenate([qp.lb, np.zeros(ns)]), "ubx": np.concatenate([qp.ub, inf])}
