/* The command shield, the viable set V and the braking laws: fmu_controller/safety.py.
 *
 * safety.py takes a short path of Python floats for finite input and a numpy path otherwise;
 * both are kept here, because they treat NaN differently: Python's max(a, b) keeps a unless
 * b > a (a NaN second argument is dropped), numpy's maximum propagates NaN and, for equal
 * values (0.0 and -0.0), returns its second argument. py_* and np_* below are those two rules.
 */
#include "nm_types.h"

#include <float.h>
#include <math.h>

static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }
static double np_maximum(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b); }
static double np_minimum(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a < b ? a : b); }

/* np.nan_to_num(x, nan=0.0, posinf=np.inf, neginf=-np.inf): NaN only. */
static double nan_to_zero(double x) { return isnan(x) ? 0.0 : x; }

/* np.nan_to_num(x, nan=0.0) with its default infinities: the largest finite floats. */
static double nan_to_num(double x)
{
  if (isnan(x)) return 0.0;
  if (isinf(x)) return x > 0.0 ? DBL_MAX : -DBL_MAX;
  return x;
}

/* np.sign: 0 for either zero, NaN for NaN. */
static double np_sign(double x)
{
  if (x > 0.0) return 1.0;
  if (x < 0.0) return -1.0;
  return x == 0.0 ? 0.0 : x;
}

/* MotionBounds.__post_init__: the viable velocity range (numpy maximum/minimum). */
void nm_bounds_derive(nm_bounds *b)
{
  for (int i = 0; i < NM; i++) {
    double span = b->theta_max[i] - b->theta_min[i];
    b->v_lo[i] = np_maximum(b->v_min[i], -span / b->c_low[i]);
    b->v_hi[i] = np_minimum(b->v_max[i], span / b->c_up[i]);
  }
}

/* all_finite. */
int nm_all_finite(const double *x, int count)
{
  for (int i = 0; i < count; i++)
    if (!isfinite(x[i])) return 0;
  return 1;
}

/* MotionBounds.position_range of one motor (numpy). */
static void position_range(const nm_bounds *b, int i, double v, double *lo, double *hi)
{
  *hi = np_minimum(b->theta_max[i], b->theta_max[i] - b->c_up[i] * v);
  *lo = np_maximum(b->theta_min[i], b->theta_min[i] - b->c_low[i] * v);
}

/* violation, through _violation_one's rows for every state: for finite input the array path
 * (numpy max over all rows, then max(0.0, worst)) gives the same number, since the max of finite
 * values does not depend on the order; any non-finite value gives inf on both paths. */
double nm_violation(const nm_bounds *b, const double *theta, const double *v, const double *a, int count)
{
  if (!nm_all_finite(theta, count * NM) || !nm_all_finite(v, count * NM) || (a && !nm_all_finite(a, count * NM)))
    return INFINITY;
  double worst = 0.0;
  for (int k = 0; k < count; k++) {
    for (int i = 0; i < NM; i++) {
      double t = theta[k * NM + i], w = v[k * NM + i];
      worst = py_max(worst, b->theta_min[i] - t);
      worst = py_max(worst, t - b->theta_max[i]);
      worst = py_max(worst, b->v_min[i] - w);
      worst = py_max(worst, w - b->v_max[i]);
      worst = py_max(worst, t + b->c_up[i] * w - b->theta_max[i]);
      worst = py_max(worst, b->theta_min[i] - (t + b->c_low[i] * w));
      if (a) {
        worst = py_max(worst, b->a_min[i] - a[k * NM + i]);
        worst = py_max(worst, a[k * NM + i] - b->a_max[i]);
      }
    }
  }
  return worst;
}

/* _clip_state (Python floats). */
static void clip_state(const nm_bounds *b, const double theta[NM], const double v[NM], double t_out[NM],
                       double v_out[NM])
{
  for (int i = 0; i < NM; i++) {
    double w = py_min(py_max(v[i], b->v_lo[i]), b->v_hi[i]);
    double hi = py_min(b->theta_max[i], b->theta_max[i] - b->c_up[i] * w);
    double lo = py_max(b->theta_min[i], b->theta_min[i] - b->c_low[i] * w);
    t_out[i] = py_min(py_max(theta[i], lo), hi);
    v_out[i] = w;
  }
}

/* The numpy clip of project_state, shield and viable_stream for one motor. */
static void np_clip_state(const nm_bounds *b, int i, double theta, double v, double *t_out, double *v_out)
{
  double w = np_minimum(np_maximum(v, b->v_lo[i]), b->v_hi[i]);
  double lo, hi;
  position_range(b, i, w, &lo, &hi);
  *t_out = np_minimum(np_maximum(theta, lo), hi);
  *v_out = w;
}

/* project_state: _clip_state for finite input, else NaN -> 0 and the numpy clip. */
void nm_project_state(const nm_bounds *b, const double theta[NM], const double v[NM], double theta_out[NM],
                      double v_out[NM])
{
  if (nm_all_finite(theta, NM) && nm_all_finite(v, NM)) {
    clip_state(b, theta, v, theta_out, v_out);
    return;
  }
  for (int i = 0; i < NM; i++) np_clip_state(b, i, nan_to_zero(theta[i]), nan_to_zero(v[i]), &theta_out[i], &v_out[i]);
}

/* stop_step: the per-motor float path when every velocity is finite, else the numpy path
 * (NaN velocities brake with a = 0). Only the velocities choose the path, as in Python. */
void nm_stop_step(const nm_bounds *b, const double theta[NM], const double v[NM], nm_command *out)
{
  double dt = b->dt;
  if (nm_all_finite(v, NM)) {
    for (int i = 0; i < NM; i++) {
      double w = v[i];
      double a = py_min(py_max(-w / dt, b->a_min[i]), b->a_max[i]);
      double w1 = w + a * dt;
      out->theta_dot[i] = fabs(a * dt + w) <= 1e-12 * py_max(1.0, fabs(w)) ? 0.0 : w1;
      out->theta[i] = theta[i] + w * dt + 0.5 * a * dt * dt;
      out->theta_ddot[i] = a;
    }
    return;
  }
  for (int i = 0; i < NM; i++) {
    double w = v[i], a;
    if (w > 0.0) a = -np_minimum(-b->a_min[i], w / dt);
    else if (w < 0.0) a = np_minimum(b->a_max[i], -w / dt);
    else a = 0.0;
    double w1 = w + a * dt;
    out->theta_dot[i] = fabs(a * dt + w) <= 1e-12 * np_maximum(1.0, fabs(w)) ? 0.0 : w1;
    out->theta[i] = theta[i] + w * dt + 0.5 * a * dt * dt;
    out->theta_ddot[i] = a;
  }
}

/* coast_step: coast where it stays in V, else that motor's stop_step (taken over all motors,
 * since the motors' velocities together choose stop_step's path). */
void nm_coast_step(const nm_bounds *b, const double theta[NM], const double v[NM], double theta_out[NM],
                   double v_out[NM])
{
  double coast[NM];
  int keep[NM], all = 1;
  for (int i = 0; i < NM; i++) {
    double lo, hi;
    coast[i] = theta[i] + v[i] * b->dt;
    position_range(b, i, v[i], &lo, &hi);
    keep[i] = coast[i] >= lo && coast[i] <= hi;
    all = all && keep[i];
  }
  nm_command stop;
  if (!all) nm_stop_step(b, theta, v, &stop);
  for (int i = 0; i < NM; i++) {
    theta_out[i] = keep[i] ? coast[i] : stop.theta[i];
    v_out[i] = keep[i] ? v[i] : stop.theta_dot[i];
  }
}

/* shield. The float path for a finite command; else its non-finite entries come from the
 * fallback (the command itself when fallback == command, Python's "is"; NULL counts as that),
 * NaN -> 0 and +-inf -> +-DBL_MAX (np.nan_to_num's defaults), the numpy clip, and change = inf. */
double nm_shield(const nm_bounds *b, const nm_command *command, const nm_command *fallback, nm_command *out)
{
  const nm_command *spare = fallback ? fallback : command;
  if (nm_all_finite(command->theta, NM) && nm_all_finite(command->theta_dot, NM) &&
      nm_all_finite(command->theta_ddot, NM)) {
    double t[NM], w[NM], a[NM];
    for (int i = 0; i < NM; i++) a[i] = py_min(py_max(command->theta_ddot[i], b->a_min[i]), b->a_max[i]);
    clip_state(b, command->theta, command->theta_dot, t, w);
    /* max over (theta, v, a) of each one's largest |new - old|, as Python's nested max */
    const double *news[3] = {t, w, a}, *olds[3] = {command->theta, command->theta_dot, command->theta_ddot};
    double change = 0.0;
    for (int g = 0; g < 3; g++) {
      double m = fabs(news[g][0] - olds[g][0]);
      for (int i = 1; i < NM; i++) m = py_max(m, fabs(news[g][i] - olds[g][i]));
      change = g == 0 ? m : py_max(change, m);
    }
    for (int i = 0; i < NM; i++) {
      out->theta[i] = t[i];
      out->theta_dot[i] = w[i];
      out->theta_ddot[i] = a[i];
    }
    return change;
  }
  for (int i = 0; i < NM; i++) {
    double t = isfinite(command->theta[i]) ? command->theta[i] : nan_to_num(spare->theta[i]);
    double w = isfinite(command->theta_dot[i]) ? command->theta_dot[i] : nan_to_num(spare->theta_dot[i]);
    double a = isfinite(command->theta_ddot[i]) ? command->theta_ddot[i] : nan_to_num(spare->theta_ddot[i]);
    out->theta_ddot[i] = np_minimum(np_maximum(a, b->a_min[i]), b->a_max[i]);
    np_clip_state(b, i, t, w, &out->theta[i], &out->theta_dot[i]);
  }
  return INFINITY;
}

/* brake_decel: Python's max of the two numpy maxima (which propagate NaN). */
double nm_brake_decel(const nm_bounds *b)
{
  double up = -b->a_min[0], low = b->a_max[0];
  for (int i = 1; i < NM; i++) {
    up = np_maximum(up, -b->a_min[i]);
    low = np_maximum(low, b->a_max[i]);
  }
  return py_max(up, low);
}

/* brake_ticks: the closed form, numpy operation for operation. */
void nm_brake_ticks(const double theta[NM], const double v[NM], double decel, double dt, long ticks,
                    double theta_out[NM], double v_out[NM])
{
  long n = ticks > 0 ? ticks : 0;
  double step = decel * dt;
  for (int i = 0; i < NM; i++) {
    double speed = fabs(v[i]);
    double sign = np_sign(v[i]);
    double full = np_maximum(ceil(speed / step) - 1.0, 0.0);
    double f = np_minimum(full, (double)n);
    double theta_f = theta[i] + f * v[i] * dt - sign * decel * dt * dt * 0.5 * f * f;
    double v_f = v[i] - sign * step * f;
    int stopping = (double)n > full;
    theta_out[i] = stopping ? theta_f + 0.5 * v_f * dt : theta_f;
    v_out[i] = stopping ? 0.0 : v_f;
  }
}

/* viable_stream: NaN -> 0, then the numpy clip of every point. */
void nm_viable_stream(const nm_bounds *b, int count, double *theta, double *v)
{
  for (int k = 0; k < count; k++)
    for (int i = 0; i < NM; i++)
      np_clip_state(b, i, nan_to_zero(theta[k * NM + i]), nan_to_zero(v[k * NM + i]), &theta[k * NM + i],
                    &v[k * NM + i]);
}
