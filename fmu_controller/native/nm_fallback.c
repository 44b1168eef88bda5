/* The controller's plans without a usable solve: the rollout of inputs from the step's initial
 * state, the braking plan, the shifted previous plan, and the steps that brake with no solve at
 * all (fmu_controller/mpc_fallback.py).
 */
#include <math.h>
#include <string.h>

#include "nm_controller_impl.h"

/* BrakingPlans._rollout. The condensing products run over j in order; numpy's matmul (BLAS) may
 * sum C_theta @ a and C_xi @ s in another order, so the last bits can differ (C_theta's rows hold
 * up to n nonzeros; the few-1e-16 relative this gives is far below the controller's tolerances). */
void nmc_rollout(const nm_controller *c, const double theta0[NM], const double v0[NM], const double *a,
                 const double *s, const double *sigma, nm_plan *out) {
  const int n = c->n;
  if (out->a != a) memmove(out->a, a, sizeof(double) * n * NM);
  if (out->sigma != sigma) memmove(out->sigma, sigma, sizeof(double) * n * NT);
  memcpy(out->theta0, theta0, sizeof out->theta0);
  memcpy(out->v0, v0, sizeof out->v0);
  for (int k = 0; k < n; k++) {
    for (int i = 0; i < NM; i++) {
      double ct = 0.0, cv = 0.0;
      for (int j = 0; j < n; j++) {
        ct += c->c_theta[k * n + j] * a[j * NM + i];
        cv += c->c_v[k * n + j] * a[j * NM + i];
      }
      out->theta[k * NM + i] = c->free_steps[k] * v0[i] + theta0[i] + ct;
      out->v[k * NM + i] = v0[i] + cv;
    }
  }
  double s_clip[NM_MAX_N];
  for (int k = 0; k < n; k++) s_clip[k] = nm_np_min(nm_np_max(s[k], 0.0), 1.0);
  for (int k = 0; k < n; k++) {
    double acc = 0.0;
    for (int j = 0; j < n; j++) acc += c->c_xi[k * n + j] * s_clip[j];
    out->xi[k] = nm_np_min(c->xi + c->xi_rate * acc, 1.0);
  }
  memcpy(out->s, s_clip, sizeof(double) * n);
  out->has_tau_lin = 0;
}

/* BrakingPlans._stop_plan: brake at the bounds for the whole horizon, path halted. */
void nmc_stop_plan(const nm_controller *c, const double theta0[NM], const double v0[NM], nm_plan *out) {
  double a[NM_MAX_N * NM], th[NM], v[NM];
  static const double zeros[NM_MAX_N * NT];   /* read-only: no state shared between instances */
  memcpy(th, theta0, sizeof th);
  memcpy(v, v0, sizeof v);
  for (int k = 0; k < c->n; k++) {
    nm_command cmd;
    nm_stop_step(&c->bounds, th, v, &cmd);
    memcpy(a + k * NM, cmd.theta_ddot, sizeof th);
    memcpy(th, cmd.theta, sizeof th);
    memcpy(v, cmd.theta_dot, sizeof v);
  }
  nmc_rollout(c, theta0, v0, a, zeros, zeros, out);
}

/* BrakingPlans._fallback: the previous plan shifted by one step if it is still consistent with
 * the measurement and viable (FALLBACK_SHIFTED), else the braking plan (FALLBACK_STOP). */
int nmc_fallback(nm_controller *c, const double theta0[NM], const double v0[NM], const double theta_m[NM],
                 nm_plan *out) {
  const int n = c->n;
  const nm_plan *prev = &c->plan;
  if (c->has_plan && c->shifted_fallbacks < n - 1) {
    double gap = fabs(theta_m[0] - prev->theta[0]);   /* np.max: a NaN propagates, and fails the test below */
    for (int i = 1; i < NM; i++) gap = nm_np_max(gap, fabs(theta_m[i] - prev->theta[i]));
    if (gap <= c->cfg->fallback_tol_rad) {
      double a[NM_MAX_N * NM], s[NM_MAX_N], sigma[NM_MAX_N * NT];
      memcpy(a, prev->a + NM, sizeof(double) * (n - 1) * NM);
      memset(a + (n - 1) * NM, 0, sizeof(double) * NM);
      memcpy(s, prev->s + 1, sizeof(double) * (n - 1));
      s[n - 1] = 0.0;
      memcpy(sigma, prev->sigma + NT, sizeof(double) * (n - 1) * NT);
      memcpy(sigma + (n - 1) * NT, prev->sigma + (n - 1) * NT, sizeof(double) * NT);
      nmc_rollout(c, theta0, v0, a, s, sigma, out);
      /* the last stage brakes (a zero input could leave V) */
      nm_command last;
      nm_stop_step(&c->bounds, n > 1 ? out->theta + (n - 2) * NM : theta0, n > 1 ? out->v + (n - 2) * NM : v0,
                   &last);
      memcpy(a + (n - 1) * NM, last.theta_ddot, sizeof(double) * NM);
      nmc_rollout(c, theta0, v0, a, s, sigma, out);
      if (nm_violation(&c->bounds, out->theta, out->v, out->a, n) <= c->cfg->feasibility_tol) {
        c->shifted_fallbacks++;
        return NM_FALLBACK_SHIFTED;
      }
    }
  }
  c->shifted_fallbacks = n;   /* no plan to shift from until a solve succeeds */
  nmc_stop_plan(c, theta0, v0, out);
  return NM_FALLBACK_STOP;
}

/* BrakingPlans._braking_step: brake from (theta, v), projected into V, with no solve. Serves
 * _supervised_step and _invalid_input_step (their start states are chosen by the caller). */
void nmc_braking_step(nm_controller *c, double t_start, long k, const double theta[NM], const double v[NM],
                      int status, int command_valid, nm_step_result *out) {
  double theta0[NM], v0[NM];
  nm_project_state(&c->bounds, theta, v, theta0, v0);
  nm_plan *plan = &c->scratch_plan;
  nmc_stop_plan(c, theta0, v0, plan);
  nm_command stop, command;
  nm_stop_step(&c->bounds, theta0, v0, &stop);
  nm_shield(&c->bounds, &stop, &stop, &command);
  const double t_lin = nm_now_s();
  nm_lin lin;
  nmc_linearize(c, theta0, v0, &lin);
  const double lin_s = nm_now_s() - t_lin;
  c->shifted_fallbacks = c->n;
  nmc_finish(c, plan, &command, status, 0, NULL, 0, &lin, lin_s, 0.0, t_start, theta0, v0, k, command_valid, out);
}
