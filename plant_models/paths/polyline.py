"""A polyline with rounded corners: straight segments joined by circular arcs, at a constant speed.

Every corner of turning angle φ is rounded by an arc of radius R tangent to both segments, which
starts and ends R·tan(φ/2) from the vertex. The path is C¹ (its tangent is continuous; its
curvature jumps from 0 to 1/R where an arc begins) and parameterized by arc length, xi = s / L.
Segments are exact cubics (linear ones); each arc is split into pieces of at most
:data:`ARC_PIECE_RAD` and each piece is the cubic Hermite curve through its ends with the arc's
tangents there: measured, off the arc by 2.4e-7 R at most, and its speed off the constant one by
2e-7 (the error shrinks as the piece angle to the fourth power: 6e-5 R for π/8 pieces).

An open polyline runs from the first vertex to the last, the inner vertices rounded. A closed
one (the last vertex equals the first) has every vertex rounded and starts where its first
segment leaves the rounded corner at the first vertex.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from plant_models.paths.errors import PathError

#: Largest angle of one cubic piece of a corner arc.
ARC_PIECE_RAD = math.pi / 32.0
#: A corner turning less than this is straight (no arc); more than π minus it, a reversal.
STRAIGHT_RAD = 1e-9
#: Closest approach to a reversal (φ = π) that can still be rounded (its arc would need R·tan(φ/2) → ∞).
REVERSAL_MARGIN_RAD = 1e-3


def _hermite(p0: np.ndarray, p1: np.ndarray, m0: np.ndarray, m1: np.ndarray, h: float) -> np.ndarray:
    """(4, 3) monomial coefficients in local t in [0, h] of the cubic with ends p0, p1 and derivatives m0, m1."""
    d = (p1 - p0) / h
    return np.stack([p0, m0, (3.0 * d - 2.0 * m0 - m1) / h, (m0 + m1 - 2.0 * d) / (h * h)])


class _Pieces:
    """Cubic pieces in arc length s (m), collected in path order."""

    def __init__(self) -> None:
        self.lengths: list[float] = []
        self.coef: list[np.ndarray] = []

    def line(self, a: np.ndarray, b: np.ndarray) -> None:
        length = float(np.linalg.norm(b - a))
        if length > 1e-12:  # two roundings that meet leave no line between them
            unit = (b - a) / length
            self.lengths.append(length)
            self.coef.append(_hermite(a, b, unit, unit, length))

    def arc(self, vertex: np.ndarray, d_in: np.ndarray, d_out: np.ndarray, radius: float, phi: float) -> None:
        """The rounding of the corner at ``vertex`` from direction ``d_in`` to ``d_out`` (unit)."""
        start = vertex - radius * math.tan(phi / 2.0) * d_in
        bisector = (d_out - d_in) / np.linalg.norm(d_out - d_in)
        centre = vertex + radius / math.cos(phi / 2.0) * bisector
        e1 = (start - centre) / radius  # the arc is centre + R (cos θ e1 + sin θ d_in), θ in [0, φ]
        n = max(1, math.ceil(phi / ARC_PIECE_RAD))
        angles = np.linspace(0.0, phi, n + 1)
        for a0, a1 in zip(angles[:-1], angles[1:]):
            p = [centre + radius * (math.cos(a) * e1 + math.sin(a) * d_in) for a in (a0, a1)]
            m = [-math.sin(a) * e1 + math.cos(a) * d_in for a in (a0, a1)]
            self.lengths.append(radius * (a1 - a0))
            self.coef.append(_hermite(p[0], p[1], m[0], m[1], radius * (a1 - a0)))


def _corner(vertices: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(d_in, d_out, turning angle) at vertex ``i`` (indices taken cyclically)."""
    n = len(vertices)
    d_in = vertices[i] - vertices[(i - 1) % n]
    d_out = vertices[(i + 1) % n] - vertices[i]
    d_in, d_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
    return d_in, d_out, math.acos(max(-1.0, min(1.0, float(d_in @ d_out))))


def rounded_polyline(vertices: np.ndarray, corner_radius_m: float, *, closed: bool, rows: Sequence[int],
                     source: str) -> tuple[np.ndarray, np.ndarray]:
    """(knots (K+1,), coefficients (K, 4, 3)) in xi = s / L of the rounded polyline through
    ``vertices`` (n, 3) m (module docstring); ``closed``: the last vertex equals the first.

    ``rows``: each vertex's line in ``source`` (the file), for the errors. Raises PathError
    (field ``path_corner_radius_m``) when two roundings do not fit on the segment between them, or a
    corner reverses the direction.
    """
    v = np.asarray(vertices, dtype=float)
    if closed:
        v, rows = v[:-1], list(rows[:-1])
    n = len(v)
    corners = range(n) if closed else range(1, n - 1)
    phis, tangents = {}, np.zeros(n)
    for i in corners:
        _, _, phi = _corner(v, i)
        if phi > math.pi - REVERSAL_MARGIN_RAD:
            raise PathError(f"path_corner_radius_m: expected corners that a circle can round, got a reversal of the "
                            f"direction at row {rows[i]} of {source}", field="path_corner_radius_m")
        if phi > STRAIGHT_RAD:
            phis[i] = phi
            tangents[i] = corner_radius_m * math.tan(phi / 2.0)
    segments = range(n) if closed else range(n - 1)
    for i in segments:
        j = (i + 1) % n
        length = float(np.linalg.norm(v[j] - v[i]))
        if tangents[i] + tangents[j] > length * (1.0 + 1e-12):
            fit = length / (tangents[i] + tangents[j]) * corner_radius_m
            raise PathError(f"path_corner_radius_m: expected at most {fit:.6g} m for the corners at rows {rows[i]} and "
                            f"{rows[j]} of {source} (their roundings must fit on the {length:.6g} m between them), "
                            f"got {corner_radius_m!r}", field="path_corner_radius_m")
    pieces = _Pieces()
    order = list(range(n)) + [0] if closed else list(range(n))
    for a, b in zip(order[:-1], order[1:]):
        d = (v[b] - v[a]) / np.linalg.norm(v[b] - v[a])
        pieces.line(v[a] + tangents[a] * d, v[b] - tangents[b] * d)
        if b in phis:
            d_in, d_out, _ = _corner(v, b)
            pieces.arc(v[b], d_in, d_out, corner_radius_m, phis[b])
    lengths = np.array(pieces.lengths)
    total = float(lengths.sum())
    knots = np.concatenate([[0.0], np.cumsum(lengths)]) / total
    knots[-1] = 1.0
    scale = total ** np.arange(4)  # d^k P / dxi^k = L^k d^k P / ds^k
    return knots, np.array(pieces.coef) * scale[None, :, None]
