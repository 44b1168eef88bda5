/* The desired tip path P_d(xi) and dP_d/dxi: plant_models/paths (base.py, trig.py, piecewise.py).
 *
 * A piecewise cubic (NM_PATH_PIECEWISE) keeps PiecewiseCubic's arrays as they are in numpy:
 * knots[segments + 1], increasing from 0 to 1, and coef = coef.reshape(-1) of its (K, 4, 3)
 * array, segment-major: segment i, power k, component j at coef[12 * i + 3 * k + j] (the
 * layout _casadi_parts indexes too).
 */
#include "nm_types.h"

#include <math.h>
#include <stdlib.h>

/* trig.circle_parts (eq. 4). */
static void circle_parts(const nm_path *path, double xi, double p[3], double dp[3])
{
  double a = path->alpha_f * xi;
  double c = cos(a), s = sin(a);
  p[0] = path->radius * c;
  p[1] = path->radius * s;
  p[2] = path->z;
  dp[0] = path->alpha_f * (-path->radius * s);
  dp[1] = path->alpha_f * (path->radius * c);
  dp[2] = 0.0;
}

/* trig.ellipse_parts, with u and v from trig.ellipse_axes (the configuration computes them). */
static void ellipse_parts(const nm_path *path, double xi, double p[3], double dp[3])
{
  double a = path->alpha_f * xi;
  double c = cos(a), s = sin(a);
  for (int i = 0; i < 3; i++) {
    p[i] = path->centre[i] + path->u[i] * c + path->v[i] * s;
    dp[i] = path->alpha_f * (path->v[i] * c - path->u[i] * s);
  }
}

/* PiecewiseCubic._locate: clip(searchsorted(knots, xi, side="right") - 1, 0, K - 1). The
 * bisection counts the knots <= xi; numpy sorts NaN after every number, so NaN counts all. */
static int locate(const nm_path *path, double xi)
{
  int n = path->segments + 1, count;
  if (isnan(xi)) {
    count = n;
  } else {
    int lo = 0, hi = n;   /* knots[:lo] <= xi, knots[hi:] > xi */
    while (lo < hi) {
      int mid = lo + (hi - lo) / 2;
      if (path->knots[mid] <= xi) lo = mid + 1;
      else hi = mid;
    }
    count = lo;
  }
  int i = count - 1;
  if (i > path->segments - 1) i = path->segments - 1;
  if (i < 0) i = 0;
  return i;
}

/* PiecewiseCubic._numpy_parts: horner(c, t, 0) and horner(c, t, 1) (piecewise.horner). */
static void piecewise_parts(const nm_path *path, double xi, double p[3], double dp[3])
{
  int i = locate(path, xi);
  double t = xi - path->knots[i];
  const double *c = path->coef + 12 * i;
  for (int j = 0; j < 3; j++) {
    double c0 = c[j], c1 = c[3 + j], c2 = c[6 + j], c3 = c[9 + j];
    p[j] = c0 + t * (c1 + t * (c2 + t * c3));
    dp[j] = c1 + t * (2.0 * c2 + t * (3.0 * c3));
  }
}

/* TipPath._numpy_parts of the path's shape. */
static void parts(const nm_path *path, double xi, double p[3], double dp[3])
{
  if (path->shape == NM_PATH_CIRCLE) circle_parts(path, xi, p, dp);
  else if (path->shape == NM_PATH_ELLIPSE) ellipse_parts(path, xi, p, dp);
  else piecewise_parts(path, xi, p, dp);
}

/* TipPath.point for one xi (no clamping, as in Python). */
void nm_path_point(const nm_path *path, double xi, double p[3])
{
  double dp[3];
  parts(path, xi, p, dp);
}

/* TipPath.reference: np.minimum(xi, 1.0) (a NaN stays NaN), and a zero tangent where xi >= 1. */
void nm_path_reference(const nm_path *path, int count, const double *xi, double *p, double *dp)
{
  for (int k = 0; k < count; k++) {
    double x = isnan(xi[k]) ? xi[k] : (xi[k] < 1.0 ? xi[k] : 1.0);
    parts(path, x, p + 3 * k, dp + 3 * k);
    if (xi[k] >= 1.0) dp[3 * k] = dp[3 * k + 1] = dp[3 * k + 2] = 0.0;
  }
}

/* Frees what a piecewise path owns; the path stays valid to free again. */
void nm_path_free(nm_path *path)
{
  free(path->knots);
  free(path->coef);
  path->knots = path->coef = NULL;
  path->segments = 0;
}
