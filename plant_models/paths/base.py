"""What every desired tip path offers: P_d(xi) and dP_d/dxi over xi in [0, 1], in numpy and casadi.

A path is a curve in the base frame (m) over the path parameter xi: the MPC advances xi by
s·dt/T per step, so T is the nominal time of the whole path at s = 1. The end of the path holds:
the reference of a parameter beyond 1 is P_d(1) with a zero tangent (the QP's ``P_d(min(xi, 1))``).

A subclass gives :meth:`TipPath._numpy_parts` and :meth:`TipPath._casadi_parts` (the point and
its tangent at xi in [0, 1]); everything else (clamping at the end, stacking, hashing) is here.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class TipPath:
    """A desired tip path (module docstring). ``shape``: its kind; ``closed``: P_d(1) = P_d(0).

    Two paths are equal when they are the same curve: the same ``key`` (the shape and its data).
    """

    shape: str = ""
    closed: bool = False
    #: Its casadi form takes SX too (a closed form); else MX only (a segment looked up at run time).
    sx_form: bool = True

    # --- what a subclass gives ----------------------------------------------------------------------

    def _numpy_parts(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P_d, dP_d/dxi), each (..., 3), at ``xi`` (...) in [0, 1]."""
        raise NotImplementedError

    def _casadi_parts(self, xi: Any) -> tuple[Any, Any]:
        """(P_d, dP_d/dxi) as casadi 3×1 expressions of a scalar expression ``xi`` in [0, 1] (MX:
        every path; SX: the closed-form ones)."""
        raise NotImplementedError

    @property
    def key(self) -> tuple:
        """What identifies the curve (hashable): the shape and its numbers."""
        raise NotImplementedError

    def describe(self) -> str:
        """The path in words, with the parameters that define it (for messages)."""
        raise NotImplementedError

    # --- numpy --------------------------------------------------------------------------------------

    def point(self, xi: Any) -> np.ndarray:
        """P_d(xi), shape (..., 3) m, for xi (...) in [0, 1]."""
        return self._numpy_parts(np.asarray(xi, dtype=float))[0]

    def tangent(self, xi: Any) -> np.ndarray:
        """dP_d/dxi, shape (..., 3) m, for xi (...) in [0, 1]."""
        return self._numpy_parts(np.asarray(xi, dtype=float))[1]

    def reference(self, xi: Any) -> tuple[np.ndarray, np.ndarray]:
        """(P_d(min(xi, 1)), dP_d/dxi there, zero from xi >= 1), each (..., 3): what the QP
        linearizes the path with at the stages' xi (...), which may run past the end."""
        xi = np.asarray(xi, dtype=float)
        p, dp = self._numpy_parts(np.minimum(xi, 1.0))
        dp[xi >= 1.0] = 0.0  # a fresh array of the parts: zeroed in place (this runs every step)
        return p, dp

    # --- casadi -------------------------------------------------------------------------------------

    def casadi_reference(self, xi: Any) -> tuple[Any, Any]:
        """:meth:`reference` as casadi 3×1 expressions of a scalar casadi MX expression ``xi``."""
        import casadi as ca

        p, dp = self._casadi_parts(ca.fmin(xi, 1.0))
        return p, ca.if_else(xi < 1.0, dp, ca.DM.zeros(3))

    # --- identity -----------------------------------------------------------------------------------

    def __eq__(self, other: object) -> bool:
        return isinstance(other, TipPath) and self.key == other.key

    def __hash__(self) -> int:
        return hash(self.key)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.describe()})"


def stack_components(parts: list[Any]) -> np.ndarray:
    """Three numpy components (arrays or scalars, broadcast together) as one new (..., 3) array."""
    out = np.empty(np.broadcast_shapes(*(np.shape(c) for c in parts)) + (3,))
    for i, c in enumerate(parts):
        out[..., i] = c
    return out
