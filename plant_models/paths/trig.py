"""The closed-form paths: the paper's circle (eq. 4) and an ellipse, written once for numpy and casadi.

Both run ``alpha_f / 2π`` loops over xi in [0, 1] at a constant angular rate (the circle's
is the paper's; on an ellipse the tip's speed then varies with the angle, as its radius does).

The circle is kept apart from the ellipse although it is one: its numbers are eq. (4)'s
operation for operation (``r cos a``, not ``c + u cos a + v sin a``), and the controller's
results on it are compared bit for bit with those it gave before paths became data.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from plant_models.paths.base import TipPath, stack_components

NUMPY_OPS = SimpleNamespace(sin=np.sin, cos=np.cos)


def _casadi_ops() -> SimpleNamespace:
    import casadi as ca

    return SimpleNamespace(sin=ca.sin, cos=ca.cos)


def circle_parts(xi: Any, radius_m: float, z_m: float, alpha_f_rad: float,
                 ops: SimpleNamespace = NUMPY_OPS) -> tuple[list[Any], list[Any]]:
    """Eq. (4): P_d = [r cos(alpha_f xi), r sin(alpha_f xi), z] and dP_d/dxi, as component lists."""
    a = alpha_f_rad * xi
    c, s = ops.cos(a), ops.sin(a)
    return ([radius_m * c, radius_m * s, z_m],
            [alpha_f_rad * (-radius_m * s), alpha_f_rad * (radius_m * c), 0.0])


def ellipse_axes(axes_m: Sequence[float], heading_rad: float, tilt_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The semi-axis vectors (u, v), each (3,) m, of an ellipse with semi-axes ``axes_m`` = (a, b).

    u (length a) lies in the horizontal plane at ``heading_rad`` from x; v (length b) is
    perpendicular to it, tilted out of the horizontal plane by ``tilt_rad`` (a rotation of the
    ellipse's plane about u, so positive tilt lifts the +v side).
    """
    a, b = float(axes_m[0]), float(axes_m[1])
    ch, sh, ct, st = math.cos(heading_rad), math.sin(heading_rad), math.cos(tilt_rad), math.sin(tilt_rad)
    return a * np.array([ch, sh, 0.0]), b * np.array([-sh * ct, ch * ct, st])


def ellipse_parts(xi: Any, centre_m: Sequence[float], u: Sequence[float], v: Sequence[float], alpha_f_rad: float,
                  ops: SimpleNamespace = NUMPY_OPS) -> tuple[list[Any], list[Any]]:
    """P_d = c + u cos(alpha_f xi) + v sin(alpha_f xi) and dP_d/dxi, as component lists."""
    a = alpha_f_rad * xi
    c, s = ops.cos(a), ops.sin(a)
    return ([centre_m[i] + u[i] * c + v[i] * s for i in range(3)],
            [alpha_f_rad * (v[i] * c - u[i] * s) for i in range(3)])


class Circle(TipPath):
    """The paper's path, eq. (4): radius ``radius_m`` about the z axis at height ``z_m``, angle
    ``alpha_f_rad`` at xi = 1 (4π: two loops), starting on +x."""

    shape = "circle"

    def __init__(self, radius_m: float, z_m: float, alpha_f_rad: float) -> None:
        self.radius_m, self.z_m, self.alpha_f_rad = float(radius_m), float(z_m), float(alpha_f_rad)
        self.closed = math.isclose(math.cos(self.alpha_f_rad), 1.0) and self.alpha_f_rad != 0.0

    @property
    def key(self) -> tuple:
        return (self.shape, self.radius_m, self.z_m, self.alpha_f_rad)

    def describe(self) -> str:
        return f"circle of radius {self.radius_m!r} m at z = {self.z_m!r} m, alpha_f = {self.alpha_f_rad!r} rad"

    def _numpy_parts(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, dp = circle_parts(xi, self.radius_m, self.z_m, self.alpha_f_rad)
        return stack_components(p), stack_components(dp)

    def _casadi_parts(self, xi: Any) -> tuple[Any, Any]:
        import casadi as ca

        p, dp = circle_parts(xi, self.radius_m, self.z_m, self.alpha_f_rad, _casadi_ops())
        return ca.vertcat(*p), ca.vertcat(*dp)


class Ellipse(TipPath):
    """An ellipse about ``centre_m`` (3,) m with semi-axes ``axes_m`` (a, b) m, its major axis at
    ``heading_rad`` in the horizontal plane and its plane tilted by ``tilt_rad`` about that axis
    (:func:`ellipse_axes`); angle ``alpha_f_rad`` at xi = 1, starting at c + u."""

    shape = "ellipse"

    def __init__(self, centre_m: Sequence[float], axes_m: Sequence[float], heading_rad: float, tilt_rad: float,
                 alpha_f_rad: float) -> None:
        self.centre_m = tuple(float(c) for c in centre_m)
        self.axes_m = tuple(float(a) for a in axes_m)
        self.heading_rad, self.tilt_rad, self.alpha_f_rad = float(heading_rad), float(tilt_rad), float(alpha_f_rad)
        self._u, self._v = ellipse_axes(self.axes_m, self.heading_rad, self.tilt_rad)
        self.closed = math.isclose(math.cos(self.alpha_f_rad), 1.0) and self.alpha_f_rad != 0.0

    @property
    def key(self) -> tuple:
        return (self.shape, self.centre_m, self.axes_m, self.heading_rad, self.tilt_rad, self.alpha_f_rad)

    def describe(self) -> str:
        return (f"ellipse about {list(self.centre_m)} m with semi-axes {list(self.axes_m)} m, heading "
                f"{self.heading_rad!r} rad, tilt {self.tilt_rad!r} rad, alpha_f = {self.alpha_f_rad!r} rad")

    def _numpy_parts(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, dp = ellipse_parts(xi, self.centre_m, self._u, self._v, self.alpha_f_rad)
        return stack_components(p), stack_components(dp)

    def _casadi_parts(self, xi: Any) -> tuple[Any, Any]:
        import casadi as ca

        p, dp = ellipse_parts(xi, self.centre_m, self._u.tolist(), self._v.tolist(), self.alpha_f_rad,
                              _casadi_ops())
        return ca.vertcat(*p), ca.vertcat(*dp)
