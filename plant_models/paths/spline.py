"""C² cubic splines through points, and the waypoint path: a spline parameterized by arc length.

:func:`spline_coefficients` is the interpolating cubic spline (natural ends, or periodic for a
closed path) in the piecewise form of :mod:`plant_models.paths.piecewise`. A spline through
waypoints at their chord lengths does not move at a constant speed along its parameter, so
:func:`arc_length_spline` resamples it at equal arc-length steps (every waypoint kept as a
sample) and passes a second spline through the samples at their arc lengths: xi = s / L, so that
|dP_d/dxi| is the path's length L everywhere up to the resampling error (below 1e-3 L for the
shapes the tests try) and T is the time of the whole path at a constant speed. With a time column
the waypoints keep their own timing instead (:func:`timed_spline`).
"""

from __future__ import annotations

import numpy as np

from plant_models.paths.piecewise import horner

#: Gauss-Legendre nodes and weights on [-1, 1] for arc lengths (exact for a polynomial speed of
#: degree 31; the speed of a cubic is the root of a quartic, smooth between knots).
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(16)
#: Resampling of the arc-length spline: steps of at most this share of the path length, and of
#: at most RESAMPLE_TURN_RAD of turning of the tangent (a tight bend needs shorter steps).
RESAMPLE_SHARE = 1.0 / 200.0
RESAMPLE_TURN_RAD = 0.05
#: Points per segment of the table the samples are placed on (by interpolation in it).
_TABLE_POINTS = 257


def _tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """x with lower[i] x[i-1] + diag[i] x[i] + upper[i] x[i+1] = rhs[i] (Thomas; diagonally dominant here)."""
    n = diag.size
    c, d = np.empty(n), np.empty_like(rhs)
    c[0], d[0] = upper[0] / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        den = diag[i] - lower[i] * c[i - 1]
        c[i] = upper[i] / den
        d[i] = (rhs[i] - lower[i] * d[i - 1]) / den
    for i in range(n - 2, -1, -1):
        d[i] -= c[i] * d[i + 1]
    return d


def _cyclic(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """:func:`_tridiagonal` with the corners lower[0] (row 0, last column) and upper[-1] (last
    row, column 0): Sherman-Morrison on the tridiagonal part."""
    gamma = -diag[0]
    d = diag.copy()
    d[0] -= gamma
    d[-1] -= lower[0] * upper[-1] / gamma
    u = np.zeros(diag.size)
    u[0], u[-1] = gamma, upper[-1]
    x = _tridiagonal(lower, d, upper, rhs)
    z = _tridiagonal(lower, d, upper, u[:, None])[:, 0]
    factor = (x[0] + lower[0] * x[-1] / gamma) / (1.0 + z[0] + lower[0] * z[-1] / gamma)
    return x - factor[None, :] * z[:, None] if x.ndim == 2 else x - factor * z


def spline_coefficients(u: np.ndarray, y: np.ndarray, *, periodic: bool) -> np.ndarray:
    """(K, 4, 3) coefficients of the C² cubic spline through ``y`` (K+1, 3) at increasing ``u`` (K+1,).

    Natural ends (zero second derivative) for an open path; periodic (value, first and second
    derivatives equal at both ends) for a closed one, whose ``y[-1]`` must equal ``y[0]``. The
    second derivatives M at the knots solve the usual tridiagonal (cyclic) system.
    """
    u, y = np.asarray(u, dtype=float), np.asarray(y, dtype=float)
    h = np.diff(u)
    slope = np.diff(y, axis=0) / h[:, None]
    k = h.size
    if periodic:  # unknowns M_0..M_{K-1}, M_K = M_0; row i: h_{i-1} M_{i-1} + 2(h_{i-1}+h_i) M_i + h_i M_{i+1}
        hp = np.roll(h, 1)
        m = _cyclic(hp, 2.0 * (hp + h), h, 6.0 * (slope - np.roll(slope, 1, axis=0)))
        m = np.vstack([m, m[:1]])
    else:  # natural: M_0 = M_K = 0
        m = np.zeros((k + 1, 3))
        if k > 1:
            m[1:k] = _tridiagonal(h[:-1], 2.0 * (h[:-1] + h[1:]), h[1:], 6.0 * (slope[1:] - slope[:-1]))
    hh = h[:, None]
    return np.stack([y[:-1], slope - hh * (2.0 * m[:-1] + m[1:]) / 6.0, m[:-1] / 2.0,
                     (m[1:] - m[:-1]) / (6.0 * hh)], axis=1)


def _arc_length(coef: np.ndarray, t: np.ndarray) -> np.ndarray:
    """∫_0^t |P'| for each segment's coefficients ``coef`` (..., 4, 3) up to its local ``t`` (...)."""
    tau = 0.5 * t[..., None] * (_GL_NODES + 1.0)  # (..., nodes)
    c = np.moveaxis(coef, -2, 0)[:, ..., None, :]  # (4, ..., 1, 3)
    speed = np.linalg.norm(horner(c, tau[..., None], 1), axis=-1)
    return 0.5 * t * (speed @ _GL_WEIGHTS)


def _resampled(coef: np.ndarray, h: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(segment, local t) of the samples along the segments ``coef`` (K, 4, 3) of lengths ``h``:
    each segment's start, then steps of at most ``step_m`` of arc and RESAMPLE_TURN_RAD of turning.

    The steps are equal in the measure s/step_m + turning/RESAMPLE_TURN_RAD, read off a table of
    each segment (its arc length, exact by Gauss-Legendre, and the turning of its tangent)."""
    t = h[:, None] * np.linspace(0.0, 1.0, _TABLE_POINTS)  # (K, points)
    s = _arc_length(coef[:, None], t)
    d = horner(np.moveaxis(coef, -2, 0)[:, :, None, :], t[..., None], 1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    turn = np.arccos(np.clip(np.sum(d[:, 1:] * d[:, :-1], axis=-1), -1.0, 1.0))
    measure = s / step_m + np.concatenate([np.zeros((h.size, 1)), np.cumsum(turn, axis=1)], axis=1) / RESAMPLE_TURN_RAD
    pieces = np.maximum(np.ceil(measure[:, -1]).astype(int), 1)
    seg = np.repeat(np.arange(h.size), pieces)
    share = np.concatenate([np.arange(n) / n for n in pieces])
    local = np.array([np.interp(q * measure[i, -1], measure[i], t[i]) for i, q in zip(seg, share)])
    return seg, local


def arc_length_spline(points: np.ndarray, *, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """(knots (K+1,), coefficients (K, 4, 3)) in xi = s / L of a C² spline through ``points``
    (n, 3) m: the module docstring's two splines. ``closed``: ``points[-1]`` equals ``points[0]``
    and the path is periodic. Consecutive points must differ."""
    points = np.asarray(points, dtype=float)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    first = spline_coefficients(chord, points, periodic=closed)
    h = np.diff(chord)
    lengths = _arc_length(first, h)
    total = float(lengths.sum())
    seg, t = _resampled(first, h, RESAMPLE_SHARE * total)
    samples = np.vstack([horner(np.moveaxis(first[seg], -2, 0), t[:, None], 0), points[-1:]])
    s = np.concatenate([np.concatenate([[0.0], np.cumsum(lengths)])[seg] + _arc_length(first[seg], t), [total]])
    knots = s / total
    knots[-1] = 1.0
    return knots, spline_coefficients(knots, samples, periodic=closed)


def timed_spline(times_s: np.ndarray, points: np.ndarray, *, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """(knots, coefficients) of the C² spline through ``points`` (n, 3) at xi = (t − t_0)/(t_end − t_0)."""
    times_s = np.asarray(times_s, dtype=float)
    knots = (times_s - times_s[0]) / (times_s[-1] - times_s[0])
    knots[-1] = 1.0
    return knots, spline_coefficients(knots, points, periodic=closed)
