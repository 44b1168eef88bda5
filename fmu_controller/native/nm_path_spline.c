/* The piecewise cubics of a waypoint path: plant_models/paths/spline.py (spline_coefficients
 * with its tridiagonal and cyclic solves, arc_length_spline with its resampling, timed_spline)
 * and plant_models/paths/polyline.py (rounded_polyline, its corner arcs as cubic pieces).
 *
 * numpy's sums are followed where their order is known: a 3-vector's np.linalg.norm along an
 * axis adds the squares in turn; a whole-vector norm or dot is OpenBLAS's fused chain (nm_dot3);
 * ndarray.sum is numpy's pairwise sum; np.cumsum adds in turn. Where numpy's order is not
 * followed exactly, the function says so. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_path_build.h"

/* np.polynomial.legendre.leggauss(16), numpy's doubles to the bit. */
static const double GL_NODES[16] = {
    -0x1.fa92c264d787ep-1, -0x1.e39f56616f9b0p-1, -0x1.bb3403514e483p-1, -0x1.82c45dda4726bp-1,
    -0x1.3c5a466d5e8b8p-1, -0x1.d50259a43a772p-2, -0x1.205cae642337cp-2, -0x1.852bd6676a9f9p-4,
    0x1.852bd6676a9f9p-4,  0x1.205cae642337cp-2,  0x1.d50259a43a772p-2,  0x1.3c5a466d5e8b8p-1,
    0x1.82c45dda4726bp-1,  0x1.bb3403514e483p-1,  0x1.e39f56616f9b0p-1,  0x1.fa92c264d787ep-1};
static const double GL_WEIGHTS[16] = {
    0x1.bcddab4b7c228p-6, 0x1.fdfb1a2c1261ep-5, 0x1.85c4ee79cc24bp-4, 0x1.fe7af2bad3878p-4,
    0x1.325f61bca3cbep-3, 0x1.5a6ebbb5a7600p-3, 0x1.75f8c77e0c011p-3, 0x1.83feae80e4e01p-3,
    0x1.83feae80e4e01p-3, 0x1.75f8c77e0c011p-3, 0x1.5a6ebbb5a7600p-3, 0x1.325f61bca3cbep-3,
    0x1.fe7af2bad3878p-4, 0x1.85c4ee79cc24bp-4, 0x1.fdfb1a2c1261ep-5, 0x1.bcddab4b7c228p-6};

#define RESAMPLE_SHARE (1.0 / 200.0)
#define RESAMPLE_TURN_RAD 0.05
#define TABLE_POINTS 257

double nm_dot3(const double a[3], const double b[3]) { return fma(a[2], b[2], fma(a[1], b[1], a[0] * b[0])); }

double nm_norm3(const double a[3]) { return sqrt(nm_dot3(a, a)); }

/* np.linalg.norm(x, axis=-1) of a 3-vector: the squares added in turn. */
static double norm_axis(const double a[3]) { return sqrt((a[0] * a[0] + a[1] * a[1]) + a[2] * a[2]); }

/* numpy's pairwise summation (ndarray.sum of a contiguous vector). */
static double pairwise(const double *a, int n) {
  if (n < 8) {
    double res = 0.0;
    for (int i = 0; i < n; ++i) res += a[i];
    return res;
  }
  if (n <= 128) {
    double r[8];
    int i;
    for (int j = 0; j < 8; ++j) r[j] = a[j];
    for (i = 8; i < n - n % 8; i += 8)
      for (int j = 0; j < 8; ++j) r[j] += a[i + j];
    double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) res += a[i];
    return res;
  }
  int n2 = n / 2;
  n2 -= n2 % 8;
  return pairwise(a, n2) + pairwise(a + n2, n - n2);
}

double nm_path_sum(const double *a, int n) { return 0.0 + pairwise(a, n); }

/* speed @ _GL_WEIGHTS: OpenBLAS's dgemv keeps four fused partial sums (lane i % 4) and adds
 * them as (0 + 2) + (1 + 3); measured equal to numpy's but for the rows its blocking leaves
 * over (one in 257 of the table's), which can differ in the last bit. */
static double gl_sum(const double speed[16]) {
  double r[4] = {0.0, 0.0, 0.0, 0.0};
  for (int i = 0; i < 16; ++i) r[i % 4] = fma(speed[i], GL_WEIGHTS[i], r[i % 4]);
  return (r[0] + r[2]) + (r[1] + r[3]);
}

/* piecewise.horner, derivative 0 and 1, of one segment's coefficients (4, 3) at t. */
static void horner0(const double *c, double t, double p[3]) {
  for (int j = 0; j < 3; ++j) p[j] = c[j] + t * (c[3 + j] + t * (c[6 + j] + t * c[9 + j]));
}
static void horner1(const double *c, double t, double d[3]) {
  for (int j = 0; j < 3; ++j) d[j] = c[3 + j] + t * (2.0 * c[6 + j] + t * (3.0 * c[9 + j]));
}

/* spline._arc_length of one segment up to its local t. */
static double arc_length(const double *c, double t) {
  double speed[16], d[3];
  for (int q = 0; q < 16; ++q) {
    double tau = 0.5 * t * (GL_NODES[q] + 1.0);
    horner1(c, tau, d);
    speed[q] = norm_axis(d);
  }
  return 0.5 * t * gl_sum(speed);
}

/* spline._tridiagonal (Thomas) for `cols` right-hand sides side by side (rhs n x cols, in
 * place: the answer); c is scratch of n. */
static void tridiagonal(int n, const double *lower, const double *diag, const double *upper, double *rhs, int cols,
                        double *c) {
  c[0] = upper[0] / diag[0];
  for (int j = 0; j < cols; ++j) rhs[j] = rhs[j] / diag[0];
  for (int i = 1; i < n; ++i) {
    double den = diag[i] - lower[i] * c[i - 1];
    c[i] = upper[i] / den;
    for (int j = 0; j < cols; ++j) rhs[i * cols + j] = (rhs[i * cols + j] - lower[i] * rhs[(i - 1) * cols + j]) / den;
  }
  for (int i = n - 2; i >= 0; --i)
    for (int j = 0; j < cols; ++j) rhs[i * cols + j] -= c[i] * rhs[(i + 1) * cols + j];
}

/* spline._cyclic (Sherman-Morrison) for rhs (n, 3), in place; 0 if out of memory. */
static int cyclic(int n, const double *lower, const double *diag, const double *upper, double *rhs) {
  double *d = malloc(sizeof(double) * 3 * (size_t)n);
  if (!d) return 0;
  double *z = d + n, *c = z + n;
  double gamma = -diag[0];
  memcpy(d, diag, sizeof(double) * (size_t)n);
  d[0] -= gamma;
  d[n - 1] -= lower[0] * upper[n - 1] / gamma;
  for (int i = 0; i < n; ++i) z[i] = 0.0;
  z[0] = gamma;
  z[n - 1] = upper[n - 1];
  tridiagonal(n, lower, d, upper, rhs, 3, c);
  tridiagonal(n, lower, d, upper, z, 1, c);
  for (int j = 0; j < 3; ++j) {
    double factor = (rhs[j] + lower[0] * rhs[3 * (n - 1) + j] / gamma) / (1.0 + z[0] + lower[0] * z[n - 1] / gamma);
    for (int i = 0; i < n; ++i) rhs[3 * i + j] = rhs[3 * i + j] - factor * z[i];
  }
  free(d);
  return 1;
}

int nm_spline_coefficients(int k, const double *u, const double *y, int periodic, double *coef) {
  /* h, slope (k, 3), then the system's lower, diag, upper and m (k + 1, 3) */
  double *h = malloc(sizeof(double) * (size_t)(k + 3 * k + 3 * k + 3 * (k + 1) + k));
  if (!h) return 0;
  double *slope = h + k, *lower = slope + 3 * k, *diag = lower + k, *upper = diag + k, *m = upper + k,
         *c = m + 3 * (k + 1);
  for (int i = 0; i < k; ++i) h[i] = u[i + 1] - u[i];
  for (int i = 0; i < k; ++i)
    for (int j = 0; j < 3; ++j) slope[3 * i + j] = (y[3 * (i + 1) + j] - y[3 * i + j]) / h[i];
  int ok = 1;
  if (periodic) {
    for (int i = 0; i < k; ++i) {
      int p = (i + k - 1) % k;   /* np.roll(.., 1) */
      lower[i] = h[p];
      diag[i] = 2.0 * (h[p] + h[i]);
      upper[i] = h[i];
      for (int j = 0; j < 3; ++j) m[3 * i + j] = 6.0 * (slope[3 * i + j] - slope[3 * p + j]);
    }
    ok = cyclic(k, lower, diag, upper, m);
    for (int j = 0; j < 3; ++j) m[3 * k + j] = m[j];
  } else {
    for (int j = 0; j < 3; ++j) m[j] = m[3 * k + j] = 0.0;
    if (k > 1) {
      for (int i = 0; i < k - 1; ++i) {
        lower[i] = h[i];
        diag[i] = 2.0 * (h[i] + h[i + 1]);
        upper[i] = h[i + 1];
        for (int j = 0; j < 3; ++j) m[3 * (i + 1) + j] = 6.0 * (slope[3 * (i + 1) + j] - slope[3 * i + j]);
      }
      tridiagonal(k - 1, lower, diag, upper, m + 3, 3, c);
    }
  }
  for (int i = 0; ok && i < k; ++i)
    for (int j = 0; j < 3; ++j) {
      double m0 = m[3 * i + j], m1 = m[3 * (i + 1) + j];
      double *out = coef + 12 * i + j;
      out[0] = y[3 * i + j];
      out[3] = slope[3 * i + j] - h[i] * (2.0 * m0 + m1) / 6.0;
      out[6] = m0 / 2.0;
      out[9] = (m1 - m0) / (6.0 * h[i]);
    }
  free(h);
  return ok;
}

/* np.interp(x, xp, fp) of numpy's compiled_base.c, for increasing xp of n. */
static double interp(double x, const double *xp, const double *fp, int n) {
  if (isnan(x)) return x;
  if (x < xp[0]) return fp[0];
  if (x > xp[n - 1]) return fp[n - 1];
  int lo = 0, hi = n - 1;   /* the last j with xp[j] <= x */
  while (hi - lo > 1) {
    int mid = lo + (hi - lo) / 2;
    if (xp[mid] <= x) lo = mid;
    else hi = mid;
  }
  int j = xp[hi] <= x ? hi : lo;
  if (j == n - 1 || xp[j] == x) return fp[j];
  double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
  double r = slope * (x - xp[j]) + fp[j];
  if (isnan(r)) {
    r = slope * (x - xp[j + 1]) + fp[j + 1];
    if (isnan(r) && fp[j] == fp[j + 1]) r = fp[j];
  }
  return r;
}

/* spline._resampled's table and sample count of one segment: measure and t (TABLE_POINTS);
 * returns the segment's pieces. np.arccos is numpy's own (SIMD) loop; this is libm's acos,
 * which can differ from it in the last bit. */
static int segment_table(const double *c, double h, double step_m, double *measure, double *t) {
  double d[TABLE_POINTS][3], turn = 0.0;
  for (int p = 0; p < TABLE_POINTS; ++p) {
    /* np.linspace(0, 1, 257): p * (1 / 256), the last exactly 1 */
    double lin = p == TABLE_POINTS - 1 ? 1.0 : (double)p * (1.0 / (TABLE_POINTS - 1)) + 0.0;
    t[p] = h * lin;
    horner1(c, t[p], d[p]);
    double norm = norm_axis(d[p]);
    for (int j = 0; j < 3; ++j) d[p][j] /= norm;
  }
  for (int p = 0; p < TABLE_POINTS; ++p) {
    if (p > 0) {
      double dot = (d[p][0] * d[p - 1][0] + d[p][1] * d[p - 1][1]) + d[p][2] * d[p - 1][2];
      turn += acos(dot < -1.0 ? -1.0 : dot > 1.0 ? 1.0 : dot);   /* np.cumsum: in turn */
    }
    measure[p] = arc_length(c, t[p]) / step_m + turn / RESAMPLE_TURN_RAD;
  }
  double pieces = ceil(measure[TABLE_POINTS - 1]);
  return pieces < 1.0 ? 1 : (int)pieces;
}

int nm_arc_length_spline(int n, const double *points, int closed, int *segments, double **knots_out,
                         double **coef_out) {
  int k = n - 1, ok = 0, count = 0;
  double *chord = malloc(sizeof(double) * (size_t)(n + 12 * k + 2 * k + 2 * TABLE_POINTS));
  int *pieces = malloc(sizeof(int) * (size_t)k);
  double *samples = NULL, *s = NULL, *coef = NULL;
  if (!chord || !pieces) goto done;
  double *first = chord + n, *lengths = first + 12 * k, *cum = lengths + k, *measure = cum + k,
         *table_t = measure + TABLE_POINTS;
  chord[0] = 0.0;
  for (int i = 0; i < k; ++i) {
    double step[3];
    for (int j = 0; j < 3; ++j) step[j] = points[3 * (i + 1) + j] - points[3 * i + j];
    chord[i + 1] = chord[i] + norm_axis(step);
  }
  if (!nm_spline_coefficients(k, chord, points, closed, first)) goto done;
  for (int i = 0; i < k; ++i) lengths[i] = arc_length(first + 12 * i, chord[i + 1] - chord[i]);
  double total = nm_path_sum(lengths, k);
  for (int i = 0; i < k; ++i) cum[i] = i == 0 ? 0.0 : cum[i - 1] + lengths[i - 1];
  double step_m = RESAMPLE_SHARE * total;
  for (int i = 0; i < k; ++i) {
    pieces[i] = segment_table(first + 12 * i, chord[i + 1] - chord[i], step_m, measure, table_t);
    count += pieces[i];
  }
  samples = malloc(sizeof(double) * 3 * (size_t)(count + 1));
  s = malloc(sizeof(double) * (size_t)(count + 1));
  coef = malloc(sizeof(double) * 12 * (size_t)count);
  if (!samples || !s || !coef) goto done;
  for (int i = 0, q = 0; i < k; ++i) {
    const double *c = first + 12 * i;
    segment_table(c, chord[i + 1] - chord[i], step_m, measure, table_t);
    for (int a = 0; a < pieces[i]; ++a, ++q) {
      double share = (double)a / (double)pieces[i];
      double t = interp(share * measure[TABLE_POINTS - 1], measure, table_t, TABLE_POINTS);
      horner0(c, t, samples + 3 * q);
      s[q] = cum[i] + arc_length(c, t);
    }
  }
  memcpy(samples + 3 * count, points + 3 * k, sizeof(double) * 3);
  s[count] = total;
  for (int q = 0; q <= count; ++q) s[q] = s[q] / total;
  s[count] = 1.0;
  if (!nm_spline_coefficients(count, s, samples, closed, coef)) goto done;
  *segments = count;
  *knots_out = s;
  *coef_out = coef;
  s = coef = NULL;
  ok = 1;
done:
  free(chord);
  free(pieces);
  free(samples);
  free(s);
  free(coef);
  return ok;
}

int nm_timed_spline(int n, const double *times, const double *points, int closed, int *segments, double **knots_out,
                    double **coef_out) {
  double *knots = malloc(sizeof(double) * (size_t)n);
  double *coef = malloc(sizeof(double) * 12 * (size_t)(n - 1));
  if (knots && coef) {
    for (int i = 0; i < n; ++i) knots[i] = (times[i] - times[0]) / (times[n - 1] - times[0]);
    knots[n - 1] = 1.0;
    if (nm_spline_coefficients(n - 1, knots, points, closed, coef)) {
      *segments = n - 1;
      *knots_out = knots;
      *coef_out = coef;
      return 1;
    }
  }
  free(knots);
  free(coef);
  return 0;
}

/* ---- polyline.py ------------------------------------------------------------------------------ */

#define ARC_PIECE_RAD (M_PI_VALUE / 32.0)
#define M_PI_VALUE 3.141592653589793
#define STRAIGHT_RAD 1e-9
#define REVERSAL_MARGIN_RAD 1e-3

/* polyline._hermite: the (4, 3) coefficients in local t in [0, h] into c. */
static void hermite(const double p0[3], const double p1[3], const double m0[3], const double m1[3], double h,
                    double *c) {
  for (int j = 0; j < 3; ++j) {
    double d = (p1[j] - p0[j]) / h;
    c[j] = p0[j];
    c[3 + j] = m0[j];
    c[6 + j] = (3.0 * d - 2.0 * m0[j] - m1[j]) / h;
    c[9 + j] = (m0[j] + m1[j] - 2.0 * d) / (h * h);
  }
}

/* polyline._Pieces: lengths and coefficients in path order (sized for every piece by the caller). */
typedef struct {
  int count;
  double *lengths, *coef;
} pieces;

/* _Pieces.line */
static void line(pieces *out, const double a[3], const double b[3]) {
  double ab[3], unit[3];
  for (int j = 0; j < 3; ++j) ab[j] = b[j] - a[j];
  double length = nm_norm3(ab);
  if (length > 1e-12) {   /* two roundings that meet leave no line between them */
    for (int j = 0; j < 3; ++j) unit[j] = ab[j] / length;
    out->lengths[out->count] = length;
    hermite(a, b, unit, unit, length, out->coef + 12 * out->count);
    out->count++;
  }
}

/* polyline._corner: d_in, d_out and the turning angle at vertex i (indices cyclic). */
static double corner(const double *v, int n, int i, double d_in[3], double d_out[3]) {
  const double *prev = v + 3 * ((i - 1 + n) % n), *at = v + 3 * i, *next = v + 3 * ((i + 1) % n);
  for (int j = 0; j < 3; ++j) {
    d_in[j] = at[j] - prev[j];
    d_out[j] = next[j] - at[j];
  }
  double ni = nm_norm3(d_in), no = nm_norm3(d_out);
  for (int j = 0; j < 3; ++j) {
    d_in[j] /= ni;
    d_out[j] /= no;
  }
  double dot = nm_dot3(d_in, d_out);
  return acos(fmax(-1.0, fmin(1.0, dot)));
}

/* The pieces of _Pieces.arc; each of angle phi / n. */
static int arc_pieces(double phi) {
  double n = ceil(phi / ARC_PIECE_RAD);
  return n < 1.0 ? 1 : (int)n;
}

/* _Pieces.arc: the rounding of the corner at vertex from d_in to d_out. */
static void arc(pieces *out, const double vertex[3], const double d_in[3], const double d_out[3], double radius,
                double phi) {
  double start[3], bisector[3], centre[3], e1[3], diff[3];
  double back = radius * tan(phi / 2.0);
  for (int j = 0; j < 3; ++j) {
    start[j] = vertex[j] - back * d_in[j];
    diff[j] = d_out[j] - d_in[j];
  }
  double nd = nm_norm3(diff), out_by = radius / cos(phi / 2.0);
  for (int j = 0; j < 3; ++j) {
    bisector[j] = diff[j] / nd;
    centre[j] = vertex[j] + out_by * bisector[j];
  }
  for (int j = 0; j < 3; ++j) e1[j] = (start[j] - centre[j]) / radius;
  int n = arc_pieces(phi);
  double step = phi / (double)n;   /* np.linspace(0, phi, n + 1): i * step + 0, the last phi */
  for (int i = 0; i < n; ++i) {
    double a[2] = {(double)i * step + 0.0, i + 1 == n ? phi : (double)(i + 1) * step + 0.0};
    double p[2][3], m[2][3];
    for (int e = 0; e < 2; ++e) {
      double c = cos(a[e]), s = sin(a[e]);
      for (int j = 0; j < 3; ++j) {
        p[e][j] = centre[j] + radius * (c * e1[j] + s * d_in[j]);
        m[e][j] = -s * e1[j] + c * d_in[j];
      }
    }
    out->lengths[out->count] = radius * (a[1] - a[0]);
    hermite(p[0], p[1], m[0], m[1], radius * (a[1] - a[0]), out->coef + 12 * out->count);
    out->count++;
  }
}

int nm_rounded_polyline(int count, const double *vertices, double corner_radius_m, int closed, const int *rows,
                        const char *source, int *segments, double **knots_out, double **coef_out, char *err,
                        size_t err_len) {
  nm_text msg;
  nm_text_init(&msg, err, err_len);
  int n = closed ? count - 1 : count;
  const double *v = vertices;
  double *phis = calloc((size_t)(2 * n), sizeof(double)), *tangents = phis ? phis + n : NULL;
  pieces out = {0, NULL, NULL};
  double *knots = NULL, *scratch = NULL;
  int ok = 0, most = 0;
  if (!phis) goto oom;
  for (int i = closed ? 0 : 1; i < (closed ? n : n - 1); ++i) {
    double d_in[3], d_out[3], phi = corner(v, n, i, d_in, d_out);
    if (phi > M_PI_VALUE - REVERSAL_MARGIN_RAD) {
      nm_text_printf(&msg, "path_corner_radius_m: expected corners that a circle can round, got a reversal of the "
                    "direction at row %d of %s", rows[i], source);
      goto done;
    }
    if (phi > STRAIGHT_RAD) {   /* phis[i] 0: no arc (the dict of Python holds only the arcs) */
      phis[i] = phi;
      tangents[i] = corner_radius_m * tan(phi / 2.0);
    }
  }
  for (int i = 0; i < (closed ? n : n - 1); ++i) {
    int j = (i + 1) % n;
    double ab[3];
    for (int e = 0; e < 3; ++e) ab[e] = v[3 * j + e] - v[3 * i + e];
    double length = nm_norm3(ab);
    if (tangents[i] + tangents[j] > length * (1.0 + 1e-12)) {
      double fit = length / (tangents[i] + tangents[j]) * corner_radius_m;
      nm_text_printf(&msg, "path_corner_radius_m: expected at most %.6g m for the corners at rows %d and %d of %s "
                    "(their roundings must fit on the %.6g m between them), got ", fit, rows[i], rows[j], source,
                    length);
      nm_text_float(&msg, corner_radius_m);
      goto done;
    }
  }
  for (int i = 0; i < n; ++i) most += 1 + (phis[i] > 0.0 ? arc_pieces(phis[i]) : 0);
  out.lengths = malloc(sizeof(double) * 13 * (size_t)most);
  knots = malloc(sizeof(double) * (size_t)(most + 1));
  if (!out.lengths || !knots) goto oom;
  out.coef = out.lengths + most;
  for (int a = 0; a < (closed ? n : n - 1); ++a) {
    int b = (a + 1) % n;
    double ab[3], d[3], from[3], to[3];
    for (int e = 0; e < 3; ++e) ab[e] = v[3 * b + e] - v[3 * a + e];
    double length = nm_norm3(ab);
    for (int e = 0; e < 3; ++e) {
      d[e] = ab[e] / length;
      from[e] = v[3 * a + e] + tangents[a] * d[e];
      to[e] = v[3 * b + e] - tangents[b] * d[e];
    }
    line(&out, from, to);
    if (phis[b] > 0.0) {
      double d_in[3], d_out[3];
      corner(v, n, b, d_in, d_out);
      arc(&out, v + 3 * b, d_in, d_out, corner_radius_m, phis[b]);
    }
  }
  double total = nm_path_sum(out.lengths, out.count);
  double run = 0.0;   /* np.cumsum: in turn */
  knots[0] = 0.0 / total;
  for (int i = 0; i < out.count; ++i) {
    run = i == 0 ? out.lengths[0] : run + out.lengths[i];
    knots[i + 1] = run / total;
  }
  knots[out.count] = 1.0;
  /* total ** np.arange(4): numpy's power loop (its SIMD pow on this library's builds) can differ
   * from libm's pow in the last bit */
  double scale[4] = {pow(total, 0.0), pow(total, 1.0), pow(total, 2.0), pow(total, 3.0)};
  for (int i = 0; i < out.count; ++i)
    for (int k = 0; k < 4; ++k)
      for (int j = 0; j < 3; ++j) out.coef[12 * i + 3 * k + j] *= scale[k];
  scratch = malloc(sizeof(double) * 12 * (size_t)out.count);
  if (!scratch) goto oom;
  memcpy(scratch, out.coef, sizeof(double) * 12 * (size_t)out.count);
  *segments = out.count;
  *knots_out = knots;
  *coef_out = scratch;
  knots = scratch = NULL;
  ok = 1;
  goto done;
oom:
  nm_text_put(&msg, "path_file: out of memory building the polyline");
done:
  free(phis);
  free(out.lengths);
  free(knots);
  free(scratch);
  return ok;
}
