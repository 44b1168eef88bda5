"""A path as a piecewise cubic polynomial in xi: the form every path given by points takes.

Segment i covers [knots[i], knots[i+1]] (knots from 0 to 1, increasing) and is
P(xi) = c0 + c1 t + c2 t² + c3 t³ with t = xi − knots[i] (coefficients (K, 4, 3), m per power of
xi). The spline through waypoints and the rounded polyline build one; numpy finds a point's
segment by bisection, casadi (MX) by ``casadi.low`` and an indexed read of the coefficients, so
its cost does not grow with the number of segments (used by the exact NLP only: the QP takes the
path's values at its stages from numpy, so no path is ever compiled into C).
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from plant_models.paths.base import TipPath


def horner(coef: Any, t: Any, derivative: int = 0) -> Any:
    """The ``derivative``-th derivative (0, 1 or 2) in t of c0 + c1 t + c2 t² + c3 t³.

    ``coef``: anything indexed ``coef[k]`` for the power k (numpy (4, ..., 3) slices or casadi
    rows); the same lines serve both.
    """
    if derivative == 0:
        return coef[0] + t * (coef[1] + t * (coef[2] + t * coef[3]))
    if derivative == 1:
        return coef[1] + t * (2.0 * coef[2] + t * (3.0 * coef[3]))
    return 2.0 * coef[2] + t * (6.0 * coef[3])


class PiecewiseCubic(TipPath):
    """The piecewise cubic of the module docstring.

    ``knots`` (K+1,) from 0 to 1, increasing; ``coef`` (K, 4, 3); ``shape``: which kind of path it
    represents ("polyline", "waypoints"); ``closed``: whether it ends where it starts (with its
    tangent); ``source``: where its data came from (a file), for messages.
    """

    sx_form = False

    def __init__(self, knots: np.ndarray, coef: np.ndarray, *, shape: str, closed: bool, source: str = "") -> None:
        knots = np.array(knots, dtype=float)
        coef = np.array(coef, dtype=float)
        if knots.ndim != 1 or knots.size < 2 or coef.shape != (knots.size - 1, 4, 3):
            raise ValueError(f"knots, coef: expected shapes (K+1,) and (K, 4, 3), got {knots.shape} and {coef.shape}")
        if knots[0] != 0.0 or knots[-1] != 1.0 or not np.all(np.diff(knots) > 0.0):
            raise ValueError(f"knots: expected increasing from 0 to 1, got {knots[:3]} ... {knots[-3:]}")
        knots.setflags(write=False)
        coef.setflags(write=False)
        self.knots, self.coef = knots, coef
        self.shape, self.closed, self.source = shape, bool(closed), source
        self._digest = hashlib.sha256(knots.tobytes() + coef.tobytes()).hexdigest()

    @property
    def segments(self) -> int:
        return self.coef.shape[0]

    @property
    def key(self) -> tuple:
        return (self.shape, self.closed, self._digest)

    def describe(self) -> str:
        kind = "closed " if self.closed else ""
        where = f" from {self.source}" if self.source else ""
        return f"{kind}{self.shape} path{where} ({self.segments} cubic segments)"

    def _locate(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(segment index, local t) of every xi in [0, 1]; xi = 1 falls in the last segment."""
        i = np.clip(np.searchsorted(self.knots, xi, side="right") - 1, 0, self.segments - 1)
        return i, xi - self.knots[i]

    def derivative(self, xi: Any, order: int) -> np.ndarray:
        """d^order P / dxi^order (order 0, 1 or 2) at xi (...), shape (..., 3)."""
        xi = np.asarray(xi, dtype=float)
        i, t = self._locate(xi)
        c = np.moveaxis(self.coef[i], -2, 0)  # (4, ..., 3)
        return horner(c, t[..., None], order)

    def _numpy_parts(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i, t = self._locate(xi)
        c = np.moveaxis(self.coef[i], -2, 0)
        return horner(c, t[..., None], 0), horner(c, t[..., None], 1)

    def _casadi_parts(self, xi: Any) -> tuple[Any, Any]:
        import casadi as ca

        if not isinstance(xi, ca.MX):
            raise TypeError(f"xi: expected a casadi MX expression (the segment is looked up at run time), "
                            f"got {type(xi).__name__}")
        knots = ca.MX(ca.DM(self.knots))
        coef = ca.MX(ca.DM(self.coef.reshape(-1)))  # segment-major: segment i's 12 numbers at 12 i
        i = ca.fmax(ca.fmin(ca.low(knots, xi), self.segments - 1), 0)  # the last knot is in the last segment
        rows = [ca.vertcat(*[coef[12 * i + 3 * k + j] for j in range(3)]) for k in range(4)]
        t = xi - knots[i]
        return horner(rows, t, 0), horner(rows, t, 1)
