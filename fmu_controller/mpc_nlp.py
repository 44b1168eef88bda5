"""The exact NLP of the MPC (``solver_mode = "nlp"``, the reference the real-time iteration is
measured against): the condensed problem of :mod:`fmu_controller.mpc_problem` with the exact tip
P(theta) and path P_d(xi) instead of their linearization, for ``casadi.nlpsol``."""

from __future__ import annotations

from fmu_controller.mpc_problem import NM, ProblemBuilder
from plant_models import kinematics as K
from plant_models.paths.base import TipPath


class NlpBuilder(ProblemBuilder):
    """:class:`~fmu_controller.mpc_problem.ProblemBuilder` with the exact NLP."""

    def nlp(self, path: TipPath) -> dict:
        """The NLP dict for ``casadi.nlpsol`` (x = z, p = the parameter vector; its ``p_d``, ``dp_d``
        unused) on the exact ``path``, and its bounds function.

        A closed-form path (``path.sx_form``) is written into the SX graph of the QP's terms. A path
        from points looks its segment up at run time, which needs MX: the SX terms are then called
        from an MX graph (an SX graph would hold every segment, and build for minutes; on the
        circle the MX graph solved 65x slower per step, measured, so the closed-form paths keep SX).
        """
        ca, n = self.ca, self.n
        self._g = self._parts()
        g = self._g
        h_rest, g_rest, a_mat, lba, uba, lbx, ubx = self._quadratic_rest()
        z = ca.SX.sym("z", self.nz)
        a_m = ca.reshape(z[:NM * n], NM, n)
        theta, xi = self._states(a_m, z[NM * n:NM * n + n])
        tips = ca.horzcat(*[ca.vertcat(*K.tip_position(theta[:, k], K.casadi_ops())) for k in range(n)])
        quadratic = 0.5 * ca.mtimes([z.T, h_rest, z]) + ca.dot(g_rest, z)
        bounds = ca.Function("mpc_nlp_bounds", [self.p], [lba, uba, lbx, ubx], ["p"], ["lba", "uba", "lbx", "ubx"])
        x, p, rows, wp = z, self.p, ca.mtimes(a_mat, z), g["w_p"]
        if not path.sx_form:
            inner = ca.Function("mpc_nlp_terms", [z, self.p], [quadratic, tips, xi, wp, rows])
            x, p = ca.MX.sym("z", self.nz), ca.MX.sym("p", self.layout.size)
            quadratic, tips, xi, wp, rows = inner(x, p)
        track = 0
        for k in range(n):
            e = tips[:, k] - path.casadi_reference(xi[k])[0]
            track += 0.5 * ca.dot(e, wp * e)
        return {"nlp": {"x": x, "p": p, "f": track + quadratic, "g": rows}, "bounds": bounds}
