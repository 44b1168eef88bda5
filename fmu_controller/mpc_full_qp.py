"""The full Gauss-Newton QP of one step as one casadi function, for the generic QP backends.

The solve path's backends that take a whole QP (qpOASES, proxqp, osqp through casadi's
``qpsol``; :class:`~fmu_controller.solve_path.FullQpPath`) get it here: the Hessian, gradient and
constraint matrix written out over the horizon, the slacks as variables. The default DAQP path
uses the compact pieces of :meth:`~fmu_controller.mpc_problem.ProblemBuilder.qp_parts_function`
instead, whose code does not grow with N³.
"""

from __future__ import annotations

import numpy as np

from fmu_controller.mpc_problem import NM, NT, ProblemBuilder


class FullQpBuilder(ProblemBuilder):
    """:class:`~fmu_controller.mpc_problem.ProblemBuilder` with the full QP data."""

    def _tracking_gn(self) -> tuple:
        """Gauss-Newton Hessian and gradient (in z) of the tracking term at (a_bar, s_bar)."""
        ca, n = self.ca, self.n
        g = self._g
        theta_bar, _ = self._states(g["a_bar_m"], g["s_bar"])
        wp = g["w_p"]
        h_aa = ca.DM(NM * n, NM * n)
        h_as = ca.DM(NM * n, n)
        h_ss = ca.DM(n, n)
        y_cols, u_vals = [], []
        fac = self.dt / g["period"]
        for k in range(n):
            th = theta_bar[:, k]
            pk, jk = self._tip(th)
            pd, dpd = g["p_d_m"][:, k], g["dp_d_m"][:, k]
            e = pk - pd
            q_aa = ca.mtimes([jk.T, ca.diag(wp), jk])
            q_as = ca.mtimes(jk.T, wp * dpd)
            rho = ca.dot(dpd, wp * dpd)
            ct, cx = self.c_theta[k], self.c_xi[k]
            h_aa += ca.kron(self._sparse(np.outer(ct, ct)), q_aa)
            h_as += -fac * ca.kron(self._sparse(np.outer(ct, cx)), q_as)
            h_ss += fac * fac * rho * self._sparse(np.outer(cx, cx))
            y_cols.append(ca.mtimes(jk.T, wp * e))
            u_vals.append(-fac * ca.dot(dpd, wp * e))
        y = ca.horzcat(*y_cols)  # 5×n
        g_a = ca.vec(ca.mtimes(y, ca.DM(self.c_theta)))
        g_s = ca.mtimes(ca.DM(self.c_xi).T, ca.vertcat(*u_vals))
        h = ca.blockcat([[h_aa, h_as, ca.DM(NM * n, NT * n)], [h_as.T, h_ss, ca.DM(n, NT * n)],
                         [ca.DM(NT * n, NM * n), ca.DM(NT * n, n), ca.DM(NT * n, NT * n)]])
        z_bar = ca.vertcat(g["a_bar"], g["s_bar"], ca.DM.zeros(NT * n))
        grad = ca.vertcat(g_a, g_s, ca.DM.zeros(NT * n)) - ca.mtimes(h, z_bar)
        return h, grad


    def qp_data_function(self):
        """casadi Function ``qp_data(p) -> (h, g, a, lba, uba, lbx, ubx)`` of the Gauss-Newton QP."""
        ca = self.ca
        self._g = self._parts()
        h_rest, g_rest, a_mat, lba, uba, lbx, ubx = self._quadratic_rest()
        h_tr, g_tr = self._tracking_gn()
        h = h_rest + h_tr
        grad = g_rest + g_tr
        # Common-subexpression elimination: the kinematics repeat the chain for P and its Jacobian
        # (measured: 88k -> 58k instructions, 0.53 -> 0.43 ms per call).
        outputs = ca.cse([h, grad, a_mat, lba, uba, lbx, ubx])
        return ca.Function("mpc_qp_data", [self.p], outputs, ["p"], ["h", "g", "a", "lba", "uba", "lbx", "ubx"])
