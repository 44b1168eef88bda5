/* Where a step starts from: the echoed plan point looked up and judged by the supervisor, then
 * the measured state anchored at the handover point (or advanced over a fixed delay) and
 * projected into the viable set (fmu_controller/mpc_measurement.py).
 */
#include <math.h>
#include <string.h>

#include "nm_controller_impl.h"

/* MeasurementIntake._start_state: the anchored measured position, theta0 and v0 projected into V,
 * and whether a state was outside V. */
void nmc_start_state(nm_controller *c, const double theta_m[NM], const double v_m[NM], long k, nm_echo echo,
                     const nm_point *sent, double theta_out[NM], double theta0[NM], double v0[NM], int *projected) {
  const nm_config *cfg = c->cfg;
  /* judged on the measurement itself: an impossible measured velocity is reported even when the
   * plan's velocity replaces it below */
  int proj = nm_violation(&c->bounds, theta_m, v_m, NULL, 1) > cfg->feasibility_tol;
  double t[NM], v[NM];
  if (cfg->measurement_delay_steps == NM_ECHO_DELAY) {
    nmc_handover(c, theta_m, v_m, k, echo, sent, t, v);
  } else {
    if (!nmc_ahead(c, theta_m, v_m, t, v)) {
      memcpy(t, theta_m, sizeof t);
      memcpy(v, v_m, sizeof v);
    }
    if (cfg->velocity_anchor_plan && c->has_last_command) memcpy(v, c->last_command.theta_dot, sizeof v);
  }
  proj = proj || nm_violation(&c->bounds, t, v, NULL, 1) > cfg->feasibility_tol;
  nm_project_state(&c->bounds, t, v, theta0, v0);
  memcpy(theta_out, t, sizeof t);
  *projected = proj;
}

/* MeasurementIntake._robot_restarted: the echo says no plan applied after plans were (the
 * driver restarted): plan again from the measured state as for the first plan. */
static void robot_restarted(nm_controller *c, const double theta_m[NM]) {
  if (c->has_robot_stream) {
    const nm_sent_plan *plan = &c->robot_plan;
    const long start = c->robot_j < PLAN_POINTS - 1 ? c->robot_j : PLAN_POINTS - 1;
    long best = start;
    double best_gap = 0.0;
    for (long i = start; i < PLAN_POINTS; i++) {   /* np.argmin: the first of equal gaps */
      double gap = 0.0;
      for (int m = 0; m < NM; m++) gap = nm_np_max(gap, fabs(plan->theta[i * NM + m] - theta_m[m]));
      if (i == start || gap < best_gap) {
        best = i;
        best_gap = gap;
      }
    }
    c->xi = nm_py_max(c->xi, plan->xi[best]);
  }
  c->has_last_command = 0;
  c->has_plan = 0;
  memset(c->lam_x, 0, sizeof c->lam_x);
  memset(c->lam_a, 0, sizeof c->lam_a);
  c->inc_count = c->inc_head = 0;
  c->has_robot_stream = 0;
  c->echo_seen = 0;
  c->lead_count = c->lead_head = 0;
  c->has_lead_clock = 0;
  c->restart_wait = 1;
  nm_supervisor_restart(&c->sup);
}

/* MeasurementIntake._observe: look up the echoed point and let the supervisor judge the
 * measurement (nothing to supervise before the first command). Returns 1 and the point in *sent
 * if the echo names a stored, reachable one. */
int nmc_observe(nm_controller *c, long k, const double theta_m[NM], const double v_m[NM], int valid,
                const double *tau_meas, nm_echo echo, nm_point *sent) {
  if (valid && echo.present && echo.ks == -1 && c->echo_seen) robot_restarted(c, theta_m);
  int has_sent = valid ? nmc_lookup(c, echo, sent) : 0;
  const int unreachable = has_sent && !nmc_plausible(c, echo, sent, v_m);
  if (unreachable) has_sent = 0;   /* no robot following that plan can be there */
  int has_age = 0;
  long plan_age = 0;
  if (has_sent) {
    const nm_sent_plan *plan = nmc_sent_get(c, echo.ks);
    c->has_robot_stream = 1;
    c->robot_ks = echo.ks;
    c->robot_j = echo.j;
    c->robot_plan = *plan;
    c->echo_seen = 1;
    has_age = 1;
    plan_age = c->plans_sent - 1 - plan->seq;
    nmc_read_lead(c, echo);
  }
  /* judged against the reference the measured state was commanded toward */
  c->xi_measured = has_sent ? sent->xi : c->xi;
  if (c->has_last_command) {
    const int known = has_sent || unreachable || !valid || !echo.present || echo.ks == -1;
    nm_plan_point point;
    const nm_plan_point *pp = NULL;
    if (has_sent) {
      memcpy(point.theta, sent->theta, sizeof point.theta);
      point.xi = sent->xi;
      point.has_increment = 1;
      memcpy(point.increment, sent->increment, sizeof point.increment);
      pp = &point;
    } else if (valid && (!echo.present || echo.ks == -1)) {
      if (!echo.present) {
        const int newest = (c->inc_head + c->inc_count - 1) % NM_MAX_DELAY;
        memcpy(point.theta, c->last_command.theta, sizeof point.theta);
        point.xi = c->xi;
        point.has_increment = 1;
        memcpy(point.increment, c->inc_theta[newest], sizeof point.increment);
      } else {
        memcpy(point.theta, c->first_anchor, sizeof point.theta);
        point.xi = c->first_xi;
        point.has_increment = 0;
        memset(point.increment, 0, sizeof point.increment);
      }
      pp = &point;
    }
    nm_supervisor_observe(&c->sup, k, valid ? theta_m : NULL, tau_meas, echo, pp, known, unreachable, has_age,
                          plan_age);
  }
  return has_sent;
}
