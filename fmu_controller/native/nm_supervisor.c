/* The safety supervisor: fmu_controller/supervisor.py (Supervisor), check for check and message
 * for message. The deques are rings: stale (maxlen STALE_WINDOW) and motion (maxlen
 * MOTION_WINDOW + 1), each with its count and the index of its oldest entry (head).
 * fault_step is -1 for Python's None.
 */
#include "nm_types.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define NUM_LEN 320            /* room for any double in %.3f (DBL_MAX has 309 digits) */

static const char *const MOTOR_NAMES[NM] = {"R", "e1", "e2", "W", "j1"};   /* params.MOTOR_NAMES */

/* A reason text, written piece by piece (never past its buffer: a cut text, not an overrun). */
typedef struct { char *buf; size_t len, pos; } text;

static void put(text *t, const char *s)
{
  while (*s && t->pos + 1 < t->len) t->buf[t->pos++] = *s++;
  t->buf[t->pos] = '\0';
}

/* A float as Python's format(x, spec) gives it for the specs used here (".3g", "g", ".2f", ".3f"):
 * C's printf rounds the same way (correctly, from the exact binary value) and writes the same
 * exponent form (1e-05, 1.23e+04), but may print a NaN as "-nan", where Python writes "nan". */
static void put_num(text *t, const char *spec, double x)
{
  char num[NUM_LEN];
  if (isnan(x)) snprintf(num, sizeof num, "nan");
  else snprintf(num, sizeof num, spec, x);
  put(t, num);
}

static void put_long(text *t, long x)
{
  char num[32];
  snprintf(num, sizeof num, "%ld", x);
  put(t, num);
}

/* f"{echo[0]}" or f"{echo[1]}"; with no echo (None) Python would raise a TypeError: "None" here. */
static void put_echo(text *t, nm_echo echo, int which)
{
  if (!echo.present) put(t, "None");
  else put_long(t, which == 0 ? echo.ks : echo.j);
}

/* numpy's max of |x| (NaN propagates). */
static double max_abs(const double *x, int n)
{
  double m = fabs(x[0]);
  for (int i = 1; i < n; i++) {
    double a = fabs(x[i]);
    if (isnan(a) || isnan(m)) m = NAN;
    else if (a > m) m = a;
  }
  return m;
}

/* Supervisor._trip: the reason is what (already in s->reason up to pos) + " at t = {k * dt:.2f} s". */
static int trip(nm_supervisor *s, long k, int code, text *what)
{
  s->fault = code;
  s->fault_step = k;
  put(what, " at t = ");
  put_num(what, "%.2f", (double)k * s->dt);
  put(what, " s");
  return code;
}

/* The reason buffer, emptied, to write a new reason into. */
/* "<what> <value><unit> > <limit><unit> (<parameter>)": the shape of every threshold breach's
 * reason in supervisor.py (value as ``spec``, the threshold as {:g}). */
static void put_breach(text *t, const char *what, const char *spec, double value, const char *unit, double limit,
                       const char *parameter)
{
  put(t, what);
  put(t, " ");
  put_num(t, spec, value);
  put(t, unit);
  put(t, " > ");
  put_num(t, "%g", limit);
  put(t, unit);
  put(t, " (");
  put(t, parameter);
  put(t, ")");
}

static text reason(nm_supervisor *s)
{
  text t = {s->reason, sizeof s->reason, 0};
  s->reason[0] = '\0';
  return t;
}

/* Supervisor.reset. */
void nm_supervisor_reset(nm_supervisor *s)
{
  s->fault = NM_FAULT_NONE;
  s->reason[0] = '\0';
  s->fault_step = -1;
  s->last_echo.present = 0;
  s->last_echo.ks = s->last_echo.j = 0;
  s->age = 0;
  s->torque_run = 0;
  s->stale_count = s->stale_head = 0;
  s->motion_count = s->motion_head = 0;
}

/* Supervisor.restart: the echo and motion history of the old session go; a latched fault stays. */
void nm_supervisor_restart(nm_supervisor *s)
{
  s->last_echo.present = 0;
  s->last_echo.ks = s->last_echo.j = 0;
  s->age = 0;
  s->stale_count = s->stale_head = 0;
  s->motion_count = s->motion_head = 0;
}

/* Supervisor.__init__. */
void nm_supervisor_init(nm_supervisor *s, const nm_supervisor_config *config, const nm_path *path, double dt)
{
  s->config = *config;
  s->path = path;
  s->dt = dt;
  nm_supervisor_reset(s);
}

/* Supervisor._judge_echo. */
static int judge_echo(nm_supervisor *s, long k, nm_echo echo, int fresh, int point_known, int unreachable,
                      int has_plan_age, long plan_age)
{
  const nm_supervisor_config *cfg = &s->config;
  if (!point_known || unreachable) {
    text t = reason(s);
    put(&t, "echo names plan step ");
    put_echo(&t, echo, 0);
    put(&t, " point ");
    put_echo(&t, echo, 1);
    put(&t, !point_known ? ", which this controller has not stored"
                         : ", past the plan's end, while the measured speed says the robot is not braking there");
    return trip(s, k, NM_FAULT_ECHO_AGE, &t);
  }
  /* judged on fresh echoes only, as in Python (a held echo ages, which the echo age judges) */
  if (fresh && has_plan_age && plan_age > cfg->echo_age_steps) {
    text t = reason(s);
    put(&t, "the robot has applied none of the ");
    put_long(&t, plan_age);
    put(&t, " plans sent after step ");
    put_echo(&t, echo, 0);
    put(&t, " > ");
    put_long(&t, cfg->echo_age_steps);
    put(&t, " (sup_echo_age): commands do not reach it");
    return trip(s, k, NM_FAULT_ECHO_AGE, &t);
  }
  if (s->age > cfg->echo_age_steps) {
    text t = reason(s);
    put(&t, "echo age ");
    put_long(&t, s->age);
    put(&t, " steps > ");
    put_long(&t, cfg->echo_age_steps);
    put(&t, " (sup_echo_age)");
    return trip(s, k, NM_FAULT_ECHO_AGE, &t);
  }
  if (s->stale_count == NM_STALE_WINDOW) {
    int sum = 0;
    for (int i = 0; i < NM_STALE_WINDOW; i++) sum += s->stale[i];
    double rate = (double)sum / NM_STALE_WINDOW;   /* int / int in Python: the correctly rounded quotient */
    if (rate > cfg->stale_rate) {
      text t = reason(s);
      put_breach(&t, "stale rate", "%.2f", rate, "", cfg->stale_rate, "sup_stale_rate");
      return trip(s, k, NM_FAULT_STALE_RATE, &t);
    }
  }
  return NM_FAULT_NONE;
}

/* Supervisor._judge_torque: worst = np.max(np.abs(tau)), so a NaN makes it NaN and over. */
static int judge_torque(nm_supervisor *s, long k, const double tau[NT])
{
  const nm_supervisor_config *cfg = &s->config;
  double worst = max_abs(tau, NT);
  int over = !isfinite(worst) || worst > cfg->torque_limit_mnm;
  s->torque_run = over ? s->torque_run + 1 : 0;
  if (s->torque_run >= cfg->torque_steps) {
    text t = reason(s);
    put_breach(&t, "torque", "%.3g", worst, " mN.m", cfg->torque_limit_mnm, "sup_torque_limit");
    put(&t, " for ");
    put_long(&t, s->torque_run);
    put(&t, " steps");
    return trip(s, k, NM_FAULT_TORQUE, &t);
  }
  return NM_FAULT_NONE;
}

/* Supervisor._judge_motion. */
static int judge_motion(nm_supervisor *s, long k, const double theta_meas[NM], const nm_plan_point *point, int fresh)
{
  const nm_supervisor_config *cfg = &s->config;
  double signed_gap[NM];
  for (int i = 0; i < NM; i++) signed_gap[i] = theta_meas[i] - point->theta[i];
  double gap = max_abs(signed_gap, NM);
  if (gap > cfg->motor_gap_rad) {
    text t = reason(s);
    put_breach(&t, "motor gap", "%.3g", gap, " rad", cfg->motor_gap_rad, "sup_motor_gap");
    return trip(s, k, NM_FAULT_MOTOR_GAP, &t);
  }
  if (!(fresh && point->has_increment)) return NM_FAULT_NONE;
  enum { CAP = NM_MOTION_WINDOW + 1 };
  int slot;
  if (s->motion_count < CAP) {
    slot = (s->motion_head + s->motion_count) % CAP;
    s->motion_count++;
  } else {
    slot = s->motion_head;
    s->motion_head = (s->motion_head + 1) % CAP;
  }
  memcpy(s->motion_theta[slot], theta_meas, sizeof s->motion_theta[slot]);
  memcpy(s->motion_inc[slot], point->increment, sizeof s->motion_inc[slot]);
  if (s->motion_count < CAP) return NM_FAULT_NONE;
  int first = s->motion_head, last = (s->motion_head + CAP - 1) % CAP;
  double size[NM], share[NM];
  for (int i = 0; i < NM; i++) {
    /* Python's sum(): 0 + inc_1 + inc_2 + ... in window order */
    double p = 0.0;
    for (int e = 1; e < CAP; e++) p = p + s->motion_inc[(first + e) % CAP][i];
    double moved = s->motion_theta[last][i] - s->motion_theta[first][i];
    size[i] = fabs(p);
    double sign = p > 0.0 ? 1.0 : p < 0.0 ? -1.0 : p == 0.0 ? 0.0 : p;   /* np.sign */
    double floor = (isnan(size[i]) || size[i] > NM_MOTION_FLOOR_RAD) ? size[i] : NM_MOTION_FLOOR_RAD;
    share[i] = size[i] >= NM_MOTION_FLOOR_RAD ? (p - moved) * sign / floor : 0.0;
  }
  /* np.argmax: the first largest, a NaN the largest of all */
  int m = 0;
  for (int i = 1; i < NM && !isnan(share[m]); i++)
    if (isnan(share[i]) || share[i] > share[m]) m = i;
  if (share[m] > cfg->motion_share) {
    text t = reason(s);
    put(&t, "motor ");
    put(&t, MOTOR_NAMES[m]);
    put(&t, ": ");
    put_num(&t, "%.3f", share[m]);
    put(&t, " of its planned motion (");
    put_num(&t, "%.3g", size[m]);
    put(&t, " rad) did not arrive > ");
    put_num(&t, "%g", cfg->motion_share);
    put(&t, " (sup_motion_share)");
    return trip(s, k, NM_FAULT_MOTOR_GAP, &t);
  }
  return NM_FAULT_NONE;
}

/* Supervisor._judge_tracking: a NaN error counts as a breach (not err <= limit). */
static int judge_tracking(nm_supervisor *s, long k, const double theta_meas[NM], const nm_plan_point *point)
{
  double tip[3], ref[3], diff[3];
  nm_tip_position(theta_meas, tip);
  nm_path_point(s->path, point->xi, ref);
  for (int i = 0; i < 3; i++) diff[i] = tip[i] - ref[i];
  double err = max_abs(diff, 3);
  if (!(err <= s->config.tracking_error_m)) {
    text t = reason(s);
    put_breach(&t, "tracking error", "%.3g", 1e3 * err, " mm", 1e3 * s->config.tracking_error_m,
               "sup_tracking_error");
    return trip(s, k, NM_FAULT_TRACKING, &t);
  }
  return s->fault;
}

/* Supervisor.observe. */
int nm_supervisor_observe(nm_supervisor *s, long k, const double *theta_meas, const double *tau_meas, nm_echo echo,
                          const nm_plan_point *point, int point_known, int unreachable, int has_plan_age,
                          long plan_age)
{
  if (!s->config.enabled || s->fault != NM_FAULT_NONE) return s->fault;
  if (!theta_meas) {   /* not a measurement: torques judged, the echo neither ages nor is stale */
    if (tau_meas) judge_torque(s, k, tau_meas);
    return s->fault;
  }
  /* echo > self._last_echo: tuples compare lexicographically */
  int fresh = !echo.present || !s->last_echo.present || echo.ks > s->last_echo.ks ||
              (echo.ks == s->last_echo.ks && echo.j > s->last_echo.j);
  if (echo.present && fresh) s->last_echo = echo;
  s->age = fresh ? 0 : s->age + 1;
  if (s->stale_count < NM_STALE_WINDOW) {
    s->stale[(s->stale_head + s->stale_count) % NM_STALE_WINDOW] = fresh ? 0 : 1;
    s->stale_count++;
  } else {
    s->stale[s->stale_head] = fresh ? 0 : 1;
    s->stale_head = (s->stale_head + 1) % NM_STALE_WINDOW;
  }
  if (judge_echo(s, k, echo, fresh, point_known, unreachable, has_plan_age, plan_age) ||
      (tau_meas && judge_torque(s, k, tau_meas)))
    return s->fault;
  if (!theta_meas || !point || !nm_all_finite(theta_meas, NM)) return s->fault;
  if (judge_motion(s, k, theta_meas, point, fresh)) return s->fault;
  return judge_tracking(s, k, theta_meas, point);
}
