"""The condensed MPC problem (2a)-(2h) as casadi functions: QP data for one Gauss-Newton step, and the NLP.

The only place the optimisation problem is written down. Decision vector (length 12·N):

    z = [a_0 .. a_{N-1} (5 each, rad/s²),  s_0 .. s_{N-1},  sigma_1 .. sigma_N (6 each, scaled)]

States are eliminated (condensed): the exact discretisation of the double integrator (2b) gives

    theta_k = theta_0 + k·dt·v_0 + sum_{j<k} (k − j − ½)·dt²·a_j,   v_k = v_0 + dt·sum_{j<k} a_j,
    xi_k = xi_0 + (dt/T)·sum_{j<k} s_j   (xi held at 1 at the end of the path: P_d(min(xi, 1))),

with constant lower-triangular matrices C_theta, C_v, C_xi (N×N). Per motor the dynamics are the
same, so every state block is a Kronecker product kron(C, ·) with a 5×5 (or 6×5) matrix: the QP
data are assembled block-wise from small matrices, never by a dense J^T J over the whole horizon.

Cost (½ of the sum over k = 1..N; weights in the paper's units, P in m, torques in mN·m):
    ||P(theta_k) − P_d(xi_k)||²_Wp  +  Ws (s_ref − s_{k−1})²  +  ||Gamma_k||²_Wt  +  ||a_{k−1}||²_Wa
    +  ||sigma_k||²_Wsigma  +  w_post ||N0 D⁻¹ (theta_k − theta_post,k)||²
where Gamma_k = tau_0 + M_p (theta_k − theta_0) + M_v (v_k − v_0) is eq. (3) linearized once at the
measured state, and the posture term pulls the motors toward a reference posture only in the null
space N0 of the tip Jacobian at the measured state (D scales motors by their half range), so it
holds the two redundant directions without biasing the tip.

Constraints: bounds on a (2e), 0 <= s <= 1 (2g), sigma >= 0 (2h); rows on theta_k (2c), v_k (2d),
the two braking rows theta_k + c v_k (viability, see safety.py), and the softened torque rows (2f)
Gamma_k − sigma_k <= tau_max, Gamma_k + sigma_k >= tau_min.

Gauss-Newton (real-time iteration): P(theta_k) and P_d(xi_k) are linearized at the states of a
given linearization point (a_bar, s_bar), usually the shifted previous solution; every other term
is already quadratic. P_d and dP_d/dxi at that point's xi_k come in as parameters (``p_d``,
``dp_d``), evaluated by the path itself (:mod:`plant_models.paths`): the QP functions hold no
path, so a new path needs no new compiled code. The NLP (:mod:`fmu_controller.mpc_nlp`) keeps the exact P and
P_d (the path's casadi form) and the same linearized torque.

Everything per step enters through one flat parameter vector (layout: :func:`parameter_layout`), so
one casadi call returns all QP data.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from fmu_controller.mpc_config import MpcConfig
from plant_models import kinematics as K
from plant_models import params as P
from plant_models.layout import Layout

NM, NT = P.N_MOTORS, P.N_TORQUES
#: The slack enters the solvers as sigma / SIGMA_SCALE (µN·m when 1e-3): with Wsigma = 1e6 the
#: Hessian entry becomes 1 instead of 1e6, next to entries near 1e-2 for the accelerations.
SIGMA_SCALE = 1e-3
#: Constraint row groups, in order, with their per-stage size.
ROW_GROUPS: tuple[tuple[str, int], ...] = (("theta", NM), ("theta_dot", NM), ("brake_up", NM),
                                           ("brake_low", NM), ("tau_up", NT), ("tau_low", NT))


@functools.lru_cache(maxsize=8)
def decision_layout(n: int) -> Layout:
    """The decision vector z of horizon ``n`` (module docstring): a (stage-major, n×5), s (n),
    sigma / SIGMA_SCALE (n×6)."""
    return Layout([("a", (n, NM)), ("s", n), ("sigma", (n, NT))])


#: The constant tail of the parameter vector: weights, the path's period T, bounds (packed by
#: :func:`config_parameters`).
CONFIG_PARAMETERS = Layout([("w_p", 3), ("w_s", 1), ("w_t", NT), ("w_a", NM), ("w_sigma", NT), ("w_post", 1),
                            ("s_ref", 1), ("period", 1), ("theta_min", NM), ("theta_max", NM), ("v_min", NM),
                            ("v_max", NM), ("a_min", NM), ("a_max", NM), ("tau_min", NT), ("tau_max", NT),
                            ("c_up", NM), ("c_low", NM), ("post_scale", NM)])


@functools.lru_cache(maxsize=8)
def parameter_layout(n: int) -> Layout:
    """The flat parameter vector for horizon ``n``: the part that changes every step (state,
    linearization point, torque model (mp, mv column-major 6×5), posture, the path's P_d and
    dP_d/dxi at the linearization point's xi_1..xi_n (stage-major, 3 each)), then CONFIG_PARAMETERS."""
    step = [("theta0", NM), ("v0", NM), ("xi0", 1), ("a_bar", NM * n), ("s_bar", n), ("tau0", NT),
            ("mp", NT * NM), ("mv", NT * NM), ("theta_post", NM * n), ("p_d", 3 * n), ("dp_d", 3 * n)]
    return Layout(step + CONFIG_PARAMETERS.pieces)


def config_part(layout: Layout) -> slice:
    """Where CONFIG_PARAMETERS sit in a parameter vector of ``layout``."""
    names = list(CONFIG_PARAMETERS)
    return layout.span(names[0], names[-1])


def config_parameters(config: MpcConfig) -> np.ndarray:
    """The constant tail of the parameter vector (CONFIG_PARAMETERS: weights, path, bounds) for ``config``."""
    c_up, c_low = config.braking_gains_s()
    half_range = 0.5 * (np.array(config.theta_max_rad) - np.array(config.theta_min_rad))
    return CONFIG_PARAMETERS.pack({
        "w_p": config.w_p, "w_s": config.w_s, "w_t": config.w_t, "w_a": config.w_a, "w_sigma": config.w_sigma,
        "w_post": config.posture_weight, "s_ref": config.s_ref,
        "period": config.path_period_s,
        "theta_min": config.theta_min_rad, "theta_max": config.theta_max_rad, "v_min": config.theta_dot_min_rad_s,
        "v_max": config.theta_dot_max_rad_s, "a_min": config.theta_ddot_min_rad_s2,
        "a_max": config.theta_ddot_max_rad_s2, "tau_min": config.tau_min_mnm, "tau_max": config.tau_max_mnm,
        "c_up": c_up, "c_low": c_low, "post_scale": half_range})


def condensing_matrices(n: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C_theta, C_v, C_xi), each (n, n): row k−1 maps inputs j = 0..n−1 to the state at k."""
    k = np.arange(1, n + 1)[:, None]
    j = np.arange(n)[None, :]
    below = j < k
    c_theta = np.where(below, (k - j - 0.5) * dt * dt, 0.0)
    c_v = np.where(below, dt, 0.0)
    c_xi = np.where(below, 1.0, 0.0)
    return c_theta, c_v, c_xi


@functools.lru_cache(maxsize=1)
def tip_kinematics_function() -> Any:
    """casadi Function ``tip_kinematics(theta) -> (P, J)``: the tip position (3) and its Jacobian
    (3×5) at one motor position, never inlined: a function that calls it once per stage holds its
    code once instead of N times (:meth:`ProblemBuilder.qp_parts_function`)."""
    import casadi as ca

    theta = ca.SX.sym("theta", NM)
    pos = ca.vertcat(*K.tip_position(theta, K.casadi_ops()))
    jac = ca.vertcat(*[ca.horzcat(*row) for row in K.tip_jacobian(theta, K.casadi_ops())])
    return ca.Function("tip_kinematics", [theta], ca.cse([pos, jac]), ["theta"], ["P", "J"], {"never_inline": True})


class ProblemBuilder:
    """Builds the casadi QP-data function and the NLP for a horizon ``n`` (built once, cached by n).

    ``kinematics_calls``: the stage kinematics as calls of :func:`tip_kinematics_function`
    instead of written out per stage (the same operations, so the same numbers).
    """

    def __init__(self, n: int, dt: float, *, kinematics_calls: bool = False) -> None:
        import casadi as ca

        self.ca = ca
        self.n, self.dt = n, dt
        self.layout = parameter_layout(n)
        self.c_theta, self.c_v, self.c_xi = condensing_matrices(n, dt)
        self.p = ca.SX.sym("p", self.layout.size)
        self.kinematics_calls = kinematics_calls
        self.nz = 12 * n

    def _tip(self, theta: Any) -> tuple[Any, Any]:
        """Tip position and Jacobian at ``theta``."""
        ca = self.ca
        if self.kinematics_calls:
            return tip_kinematics_function()(theta)
        pos = ca.vertcat(*K.tip_position(theta, K.casadi_ops()))
        return pos, ca.vertcat(*[ca.horzcat(*row) for row in K.tip_jacobian(theta, K.casadi_ops())])

    # --- pieces -------------------------------------------------------------------------------------

    def _parts(self) -> dict:
        ca, n, dt = self.ca, self.n, self.dt
        g = self.layout.parts(self.p)
        g["p_d_m"] = ca.reshape(g["p_d"], 3, n)  # 3×n: stage k's P_d in column k-1
        g["dp_d_m"] = ca.reshape(g["dp_d"], 3, n)
        ks = ca.DM(dt * np.arange(1, n + 1)).T  # 1×n
        g["theta_free"] = ca.repmat(g["theta0"], 1, n) + ca.mtimes(g["v0"], ks)  # 5×n, zero-input positions
        g["a_bar_m"] = ca.reshape(g["a_bar"], NM, n)
        g["mp_m"] = ca.reshape(g["mp"], NT, NM)
        g["mv_m"] = ca.reshape(g["mv"], NT, NM)
        return g

    def _sparse(self, m: np.ndarray):
        return self.ca.sparsify(self.ca.DM(m))

    def _small_blocks(self) -> dict:
        """The per-motor blocks of the torque and posture terms, before the Kronecker products.

        Torque: Gamma = gamma0 + G a with G = kron(C_theta, Mp) + kron(C_v, Mv), so its Hessian is
        kron(C_theta'C_theta, Mp'WtMp) + kron(C_theta'C_v, Mp'WtMv) + kron(C_v'C_theta, Mv'WtMp)
        + kron(C_v'C_v, Mv'WtMv); the posture Hessian is kron(C_theta'C_theta, rpost). g_a is the
        gradient of both terms at a = 0.
        """
        ca, n = self.ca, self.n
        g = self._g
        c_theta = self._sparse(self.c_theta)
        mp, mv = g["mp_m"], g["mv_m"]
        wt = ca.diag(g["w_t"])
        ks = ca.DM(self.dt * np.arange(1, n + 1)).T
        mp_v0 = ca.mtimes(mp, g["v0"])
        gamma0 = ca.repmat(g["tau0"], 1, n) + ca.mtimes(mp_v0, ks)  # 6×n
        # g_a = vec(Mp'Wt gamma0 C_theta + Mv'Wt gamma0 C_v) + the posture term below. gamma0 is
        # tau0 1' + (Mp v0) ks, so gamma0 C = tau0 (1'C) + (Mp v0) (ks C) with constant rows 1'C and
        # ks C: four 5-vectors times constants instead of two products over the horizon (the QP
        # pieces at N = 10: 9.2k -> 8.0k instructions).
        ones = ca.DM.ones(1, n)
        wt_tau0, wt_mpv0 = ca.mtimes(wt, g["tau0"]), ca.mtimes(wt, mp_v0)
        rows = lambda c: (self._sparse(ones @ c), self._sparse(ks @ c))  # noqa: E731 - 1'C, ks C
        (s_theta, k_theta), (s_v, k_v) = rows(self.c_theta), rows(self.c_v)
        g_a = (ca.mtimes(ca.mtimes(mp.T, wt_tau0), s_theta) + ca.mtimes(ca.mtimes(mp.T, wt_mpv0), k_theta)
               + ca.mtimes(ca.mtimes(mv.T, wt_tau0), s_v) + ca.mtimes(ca.mtimes(mv.T, wt_mpv0), k_v))
        # Posture term in the null space of the tip Jacobian at the measured state.
        jac0 = self._tip(g["theta0"])[1]
        jd = ca.mtimes(jac0, ca.diag(g["post_scale"]))
        null = ca.DM.eye(NM) - ca.mtimes([jd.T, ca.inv(ca.mtimes(jd, jd.T) + 1e-12 * ca.DM.eye(3)), jd])
        npost = ca.mtimes(null, ca.diag(1.0 / g["post_scale"]))
        symmetric = lambda x: ca.densify(ca.triu(x) + ca.triu(x, False).T)  # noqa: E731 - from the upper triangle
        rpost = g["w_post"] * symmetric(ca.mtimes(npost.T, npost))
        # e_post C_theta with theta_free = theta0 1' + v0 ks, as above.
        e_post_c = (ca.mtimes(g["theta0"], s_theta) + ca.mtimes(g["v0"], k_theta)
                    - ca.mtimes(ca.reshape(g["theta_post"], NM, n), c_theta))
        g_a = ca.vec(g_a + ca.mtimes(rpost, e_post_c))
        # Mp'WtMp and Mv'WtMv from their upper triangles, Mv'WtMp as (Mp'WtMv)': the same matrices,
        # exactly symmetric, in 0.5k fewer instructions.
        pv = ca.mtimes([mp.T, wt, mv])
        return {"pp": symmetric(ca.mtimes([mp.T, wt, mp])), "pv": pv, "vp": pv.T,
                "vv": symmetric(ca.mtimes([mv.T, wt, mv])), "rpost": rpost, "gamma0": gamma0, "g_a": g_a}

    def _quadratic_rest(self) -> tuple:
        """Hessian and gradient of every term except tracking (exact quadratics), and the constraints."""
        ca, n = self.ca, self.n
        g = self._g
        c_theta, c_v = self._sparse(self.c_theta), self._sparse(self.c_v)
        ctc = self._sparse(self.c_theta.T @ self.c_theta)
        ctv = self._sparse(self.c_theta.T @ self.c_v)
        cvc = self._sparse(self.c_v.T @ self.c_v)
        mp, mv = g["mp_m"], g["mv_m"]
        b = self._small_blocks()
        h_aa = (ca.kron(ctc, b["pp"]) + ca.kron(ctv, b["pv"]) + ca.kron(ctv.T, b["vp"]) + ca.kron(cvc, b["vv"]))
        h_aa += ca.diag(ca.repmat(g["w_a"], n, 1))
        gamma0, g_a = b["gamma0"], b["g_a"]
        h_aa += ca.kron(ctc, b["rpost"])
        # Path speed and slacks.
        h_ss = g["w_s"] * ca.DM.eye(n)
        g_s = -g["w_s"] * g["s_ref"] * ca.DM.ones(n)
        h_sig = ca.diag(ca.repmat(g["w_sigma"], n, 1)) * SIGMA_SCALE ** 2
        # Constraints.
        eye5 = ca.DM.eye(NM)
        a_theta = ca.kron(c_theta, eye5)
        a_vel = ca.kron(c_v, eye5)
        a_up = a_theta + ca.kron(c_v, ca.diag(g["c_up"]))
        a_low = a_theta + ca.kron(c_v, ca.diag(g["c_low"]))
        big_g = ca.kron(c_theta, mp) + ca.kron(c_v, mv)
        zs = ca.DM(NM * n, n)
        z_sig5 = ca.DM(NM * n, NT * n)
        z_s6 = ca.DM(NT * n, n)
        eye_sig = SIGMA_SCALE * ca.DM.eye(NT * n)
        a_mat = ca.vertcat(
            ca.horzcat(a_theta, zs, z_sig5), ca.horzcat(a_vel, zs, z_sig5), ca.horzcat(a_up, zs, z_sig5),
            ca.horzcat(a_low, zs, z_sig5), ca.horzcat(big_g, z_s6, -eye_sig), ca.horzcat(big_g, z_s6, eye_sig))
        th_free = ca.vec(g["theta_free"])
        v0_t = ca.repmat(g["v0"], n, 1)
        inf_m = -np.inf * ca.DM.ones(NM * n)
        inf_t = -np.inf * ca.DM.ones(NT * n)
        gam = ca.vec(gamma0)
        tile = lambda v: ca.repmat(v, n, 1)  # noqa: E731 - per-stage repetition
        lba = ca.vertcat(tile(g["theta_min"]) - th_free, tile(g["v_min"]) - v0_t, inf_m,
                         tile(g["theta_min"]) - th_free - tile(g["c_low"]) * v0_t,
                         inf_t, tile(g["tau_min"]) - gam)
        uba = ca.vertcat(tile(g["theta_max"]) - th_free, tile(g["v_max"]) - v0_t,
                         tile(g["theta_max"]) - th_free - tile(g["c_up"]) * v0_t, -inf_m,
                         tile(g["tau_max"]) - gam, -inf_t)
        lbx = ca.vertcat(tile(g["a_min"]), ca.DM.zeros(n), ca.DM.zeros(NT * n))
        ubx = ca.vertcat(tile(g["a_max"]), ca.DM.ones(n), np.inf * ca.DM.ones(NT * n))
        h_rest = ca.blockcat([[h_aa, ca.DM(NM * n, n), z_sig5], [ca.DM(n, NM * n), h_ss, z_s6.T],
                              [z_sig5.T, z_s6, h_sig]])
        g_rest = ca.vertcat(g_a, g_s, ca.DM.zeros(NT * n))
        return h_rest, g_rest, a_mat, lba, uba, lbx, ubx

    def _states(self, a_m, s_vec):
        """Positions (5×n) and path parameters (n) for inputs a_m (5×n) and s (n)."""
        ca = self.ca
        g = self._g
        theta = g["theta_free"] + ca.mtimes(a_m, ca.DM(self.c_theta).T)
        xi = g["xi0"] + (self.dt / g["period"]) * ca.mtimes(ca.DM(self.c_xi), s_vec)
        return theta, xi

    def _tracking_residual(self) -> tuple:
        """The tracking term as a linearized residual at (a_bar, s_bar), per stage k (3 rows each):

            r_k + Jt_k (theta_k − theta_bar_k) − ds_k (xi_k − xi_bar_k) / fac,   fac = dt / T,

        with r_k = sqrt(Wp) e_k, Jt_k = sqrt(Wp) J_k and ds_k = fac sqrt(Wp) dP_d/dxi: its squared
        norm over two is the Gauss-Newton model of the tracking term (its Hessian R'R; the full QP
        writes it out, :mod:`fmu_controller.mpc_full_qp`).
        """
        ca, n = self.ca, self.n
        g = self._g
        theta_bar, _ = self._states(g["a_bar_m"], g["s_bar"])
        sw = ca.sqrt(g["w_p"])
        fac = self.dt / g["period"]
        jt, ds, r = [], [], []
        for k in range(n):
            th = theta_bar[:, k]
            pk, jk = self._tip(th)
            pd, dpd = g["p_d_m"][:, k], g["dp_d_m"][:, k]
            jt.append(ca.mtimes(ca.diag(sw), jk))
            ds.append(fac * sw * dpd)
            r.append(sw * (pk - pd))
        return jt, ds, r

    def _tracking_gradient(self, jt: list, ds: list, r: list) -> Any:
        """The tracking term's gradient in y = (a, s) at y = 0, R'(r − R y_bar), stage by stage.

        R's block row k is (C_theta[k, :] ⊗ Jt_k, −C_xi[k, :] ⊗ ds_k), so (R y_bar)_k =
        Jt_k da_k − ds_k dx_k with da = a_bar C_theta', dx = C_xi s_bar, and R' sums the stage
        terms back through C_theta and C_xi. Written with R the products expand to N² scalar
        terms (at N = 10, 4.1k of the QP pieces' 14.8k instructions; this way 1k).
        """
        ca, n, g = self.ca, self.n, self._g
        c_theta, c_xi = self._sparse(self.c_theta), self._sparse(self.c_xi)
        da = ca.mtimes(g["a_bar_m"], c_theta.T)
        dx = ca.mtimes(c_xi, g["s_bar"])
        res = [r[k] - (ca.mtimes(jt[k], da[:, k]) - ds[k] * dx[k]) for k in range(n)]
        u_a = ca.horzcat(*[ca.mtimes(jt[k].T, res[k]) for k in range(n)])
        u_s = ca.vertcat(*[-ca.dot(ds[k], res[k]) for k in range(n)])
        return ca.vertcat(ca.vec(ca.mtimes(u_a, c_theta)), ca.mtimes(c_xi.T, u_s))

    # --- functions ------------------------------------------------------------------------------------

    def qp_parts_function(self):
        """casadi Function ``qp_parts(p) -> parts``: the same Gauss-Newton QP in a compact form.

        One flat vector laid out by :func:`qp_parts_layout` (matrices row-major), in the motion
        variables y = (a, s) (the slacks are left out, their weights included):

        - jt (N, 3, 5), ds (N, 3), sqrt_w_s: the stage pieces of the tracking residual (see
          :meth:`_tracking_residual`) and sqrt(Ws); its Jacobian R, whose R'R is their Hessian,
          has the block C_theta[k, j]·Jt_k at (stage k, a_j), −C_xi[k, j]·ds_k at (k, s_j) and
          sqrt(Ws)·I on s;
        - blocks (5, 25): the 5×5 blocks Mp'WtMp + rpost, Mp'WtMv, Mv'WtMp, Mv'WtMv, diag(Wa)
          whose Kronecker products with C_theta'C_theta, C_theta'C_v, C_v'C_theta, C_v'C_v, I
          sum to the torque, posture and acceleration Hessian in a;
        - mp, mv (6, 5): the torque linearization, whose rows on y are kron(C_theta, Mp) +
          kron(C_v, Mv);
        - the gradient;
        - theta0, v0, tau0, Mp v0 and the config bounds (:data:`BOUND_PIECES`), from which the
          caller lays out the bounds of y and of the rows (:meth:`~fmu_controller.qp_dense.DenseQpAssembler._lay_out_bounds`).

        The dense matrices (R, the torque rows) and the two dense products (R'R and the
        Kronecker sum) are left to the caller (:mod:`fmu_controller.qp_dense`): written out
        entry by entry they grow with N² and dominate the instruction count and the C compile
        time (measured at N = 20: 64k instructions and 37 s of gcc with them, 37k and 8 s
        without), while numpy lays them out from these pieces with the same products. So are
        the bounds, element-wise expressions whose 640 entries at N = 10 took 1.7k of the
        function's 7.1k instructions (the native controller runs this code every step, and
        its size is what a cold cache pays for).
        """
        ca, n = self.ca, self.n
        self._g = self._parts()
        g = self._g
        b = self._small_blocks()
        jt, ds, r = self._tracking_residual()
        _, g_rest, *_ = self._quadratic_rest()
        ny = (NM + 1) * n
        # R's block rows: stage k's residual moves with a_j through C_theta[k, j] and with s_j
        # through C_xi[k, j]; both are lower triangular, so R is a sparse expression.
        grad = g_rest[:ny] + self._tracking_gradient(jt, ds, r)
        row_major = lambda m: ca.vec(ca.densify(m).T)  # noqa: E731 - numpy reshape(rows, cols) reads it back
        blocks = [b["pp"] + b["rpost"], b["pv"], b["vp"], b["vv"], ca.diag(g["w_a"])]
        pieces = {
            "jt": ca.vertcat(*[row_major(j) for j in jt]), "ds": ca.vertcat(*ds), "sqrt_w_s": ca.sqrt(g["w_s"]),
            "blocks": ca.vertcat(*[row_major(m) for m in blocks]), "mp": row_major(g["mp_m"]),
            "mv": row_major(g["mv_m"]), "g": grad, "w_sigma": g["w_sigma"],
            "theta0": g["theta0"], "v0": g["v0"], "tau0": g["tau0"], "mp_v0": ca.mtimes(g["mp_m"], g["v0"]),
            **{name: g[name] for name in BOUND_PIECES},
        }
        layout = qp_parts_layout(n)
        missing = [name for name in layout if name not in pieces]
        if missing:
            raise ValueError(f"qp parts: layout names {missing} have no expression")
        flat = ca.vertcat(*[ca.densify(pieces[name]) for name in layout])
        return ca.Function("mpc_qp_parts", [self.p], ca.cse([flat]), ["p"], ["parts"])


#: The config bounds the QP pieces pass on (:func:`qp_parts_layout`): the bounds of y and of the
#: hard and soft rows are laid out from them by the caller (:mod:`fmu_controller.qp_dense`), entry
#: by entry as the constraint expressions of :meth:`ProblemBuilder._quadratic_rest` write them.
BOUND_PIECES: tuple[str, ...] = ("theta_min", "theta_max", "v_min", "v_max", "a_min", "a_max", "tau_min", "tau_max",
                                 "c_up", "c_low")


def row_count(n: int) -> int:
    """Number of constraint rows for horizon ``n``."""
    return n * sum(size for _, size in ROW_GROUPS)


@functools.lru_cache(maxsize=8)
def qp_parts_layout(n: int) -> Layout:
    """The output of ``qp_parts_function``: names and numpy shapes of its pieces, in order."""
    ny = (NM + 1) * n
    return Layout([("jt", (n, 3, NM)), ("ds", (n, 3)), ("sqrt_w_s", (1,)), ("blocks", (5, NM * NM)),
                   ("mp", (NT, NM)), ("mv", (NT, NM)), ("g", (ny,)), ("w_sigma", (NT,)), ("theta0", (NM,)),
                   ("v0", (NM,)), ("tau0", (NT,)), ("mp_v0", (NT,)),
                   *((name, (NT if name.startswith("tau") else NM,)) for name in BOUND_PIECES)])
