/* One step of the MPC controller (fmu_controller/mpc.py: MpcController.step, _solve, _judged and
 * the pieces they call): the measurement judged, the QP built and solved by DAQP from the
 * shifted warm start, the answer checked, and the fallback where it cannot be used.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "nm_controller_impl.h"

/* MpcController._warm_start: the linearization point and duals, the previous solution shifted by
 * one stage (z, lam_x: 12 n; lam_a: rows). */
static void warm_start(const nm_controller *c, double *z, double *lx, double *la) {
  const int n = c->n, nz = c->h->z_size, rows = c->h->rows;
  if (!c->has_plan) {
    memset(z, 0, sizeof(double) * nz);
    for (int k = 0; k < n; k++) z[NM * n + k] = c->cfg->s_ref;
    memset(lx, 0, sizeof(double) * nz);
    memset(la, 0, sizeof(double) * rows);
    return;
  }
  double full[NM_Z_PER_STAGE * NM_MAX_N];
  memcpy(full, c->plan.a, sizeof(double) * NM * n);
  memcpy(full + NM * n, c->plan.s, sizeof(double) * n);
  for (int m = 0; m < NT * n; m++) full[6 * n + m] = c->plan.sigma[m] / NM_SIGMA_SCALE;
  for (int m = 0; m < nz; m++) {
    z[m] = full[c->z_shift[m]];
    lx[m] = c->lam_x[c->z_shift[m]];
  }
  for (int m = 0; m < rows; m++) la[m] = c->lam_a[c->row_shift[m]];
}

/* MpcController._posture_at: linear interpolation on the uniform posture table, count points. */
static void posture_at(const nm_controller *c, int count, const double *xi, double *out) {
  const int g = c->cfg->posture_points - 1;
  for (int k = 0; k < count; k++) {
    const double u = nm_np_min(nm_np_max(xi[k], 0.0), 1.0) * (double)g;
    int i = u == u ? (int)u : 0;   /* u >= 0: truncation is the floor (a NaN is no index in C) */
    if (i > g - 1) i = g - 1;
    const double w = u - (double)i;
    for (int m = 0; m < NM; m++)
      out[k * NM + m] = c->cfg->posture[i * NM + m] + w * c->posture_step[i * NM + m];
  }
}

/* MpcController._parameters: the step's part of the parameter vector (its constant tail was
 * written at creation). */
static void parameters(nm_controller *c, const double theta0[NM], const double v0[NM], const double *z_bar,
                       const nm_lin *lin) {
  const int n = c->n;
  const nm_param_layout *L = &c->h->p;
  double *p = c->p;
  const double *s_bar = z_bar + NM * n;
  double xi_bar[NM_MAX_N], xi_sum[NM_MAX_N];
  for (int k = 0; k < n; k++) {   /* C_xi @ s_bar in row order (BLAS may add in another order) */
    double acc = 0.0;
    for (int j = 0; j < n; j++) acc += c->c_xi[k * n + j] * s_bar[j];
    xi_bar[k] = nm_np_min(c->xi + c->xi_rate * acc, 1.0);
  }
  memcpy(p + L->theta0, theta0, sizeof(double) * NM);
  memcpy(p + L->v0, v0, sizeof(double) * NM);
  p[L->xi0] = c->xi;
  memcpy(p + L->a_bar, z_bar, sizeof(double) * NM * n);
  memcpy(p + L->s_bar, s_bar, sizeof(double) * n);
  memcpy(p + L->tau0, lin->tau, sizeof(double) * NT);
  for (int j = 0; j < NM; j++)   /* ravel(order="F") of the (6, 5) matrices */
    for (int t = 0; t < NT; t++) {
      p[L->mp + j * NT + t] = lin->mp[t * NM + j];
      p[L->mv + j * NT + t] = lin->mv[t * NM + j];
    }
  posture_at(c, n, xi_bar, p + L->theta_post);
  /* the stages' xi summed one by one, as np.cumsum and the QP's own rollout do */
  double cum = 0.0;
  for (int k = 0; k < n; k++) {
    cum += s_bar[k];
    xi_sum[k] = c->xi + c->xi_rate * cum;
  }
  nm_path_reference(&c->cfg->path, n, xi_sum, p + L->p_d, p + L->dp_d);
}

/* MpcController._checked_plan: 1 and the rollout of a finite answer inside every constraint
 * within feasibility_tol (one call of the answer check), else 0. */
static int checked_plan(nm_controller *c, const nm_qp_solution *sol, const double theta0[NM], const double v0[NM],
                        const nm_lin *lin, nm_plan *plan) {
  const nm_horizon *h = c->h;
  const int n = c->n, nz = h->z_size;
  if (!nm_all_finite(sol->x, nz)) return 0;
  double *q = c->check_in;
  memcpy(q + h->check_in.z, sol->x, sizeof(double) * nz);
  memcpy(q + h->check_in.theta0, theta0, sizeof(double) * NM);
  memcpy(q + h->check_in.v0, v0, sizeof(double) * NM);
  q[h->check_in.xi0] = c->xi;
  memcpy(q + h->check_in.tau0, lin->tau, sizeof(double) * NT);
  for (int j = 0; j < NM; j++)
    for (int t = 0; t < NT; t++) {
      q[h->check_in.mp + j * NT + t] = lin->mp[t * NM + j];
      q[h->check_in.mv + j * NT + t] = lin->mv[t * NM + j];
    }
  const double *out = c->check_out;
  if (h->answer_check(q, c->check_out) != 0) return 0;
  /* A NaN would hide from the worst values (fmax skips it), not from the sum. The sum is taken in
   * order where numpy's is pairwise: both are non-finite exactly when an entry is, short of an
   * overflow of finite entries near 1e308. */
  double sum = 0.0;
  for (int m = 0; m < h->check_out.size; m++) sum += out[m];
  const double *worst = out + h->check_out.worst;
  for (int m = 0; m < 3; m++)
    if (worst[m] > c->cfg->feasibility_tol) return 0;
  if (!isfinite(sum)) return 0;
  memcpy(plan->theta0, theta0, sizeof plan->theta0);
  memcpy(plan->v0, v0, sizeof plan->v0);
  memcpy(plan->a, sol->x, sizeof(double) * NM * n);
  memcpy(plan->s, out + h->check_out.s, sizeof(double) * n);
  for (int m = 0; m < NT * n; m++) plan->sigma[m] = sol->x[6 * n + m] * NM_SIGMA_SCALE;
  memcpy(plan->theta, out + h->check_out.theta, sizeof(double) * NM * n);
  memcpy(plan->v, out + h->check_out.v, sizeof(double) * NM * n);
  memcpy(plan->xi, out + h->check_out.xi, sizeof(double) * n);
  memcpy(plan->tau_lin, out + h->check_out.tau, sizeof(double) * NT * n);
  plan->has_tau_lin = 1;
  return 1;
}

/* The solve time budget as mpc.py reads it: math.inf for None (nm_config: <= 0). */
static double budget_of(const nm_config *cfg) {
  return cfg->solve_time_budget_s > 0.0 ? cfg->solve_time_budget_s : INFINITY;
}

typedef struct {
  int has_sol;            /* an answer exists (None without a solve) */
  nm_qp_solution sol;     /* the last answer (its buffers are the nm_qp's) */
  int has_plan;           /* its checked plan is in the scratch plan */
  int iterations;
  double data_s, solver_s;
} solve_out;

/* MpcController._solve: rti_iterations Gauss-Newton steps from the shifted warm start, stopping
 * at the first rejected answer or once over the time budget. */
static void solve(nm_controller *c, const double theta0[NM], const double v0[NM], const nm_lin *lin, double lin_s,
                  solve_out *r) {
  const nm_config *cfg = c->cfg;
  memset(r, 0, sizeof *r);
  if (!nm_all_finite(lin->tau, NT) || !nm_all_finite(lin->mp, NT * NM) || !nm_all_finite(lin->mv, NT * NM)) return;
  const double budget_s = budget_of(cfg);
  const int nz = c->h->z_size, rows = c->h->rows;
  warm_start(c, c->warm_z, c->warm_lx, c->warm_la);
  for (int it = 0; it < cfg->rti_iterations; it++) {
    parameters(c, theta0, v0, c->warm_z, lin);
    double build_s = 0.0, solve_s = 0.0;
    nm_qp_solve(c->qp, c->p, c->warm_lx, c->warm_la, &r->sol, &build_s, &solve_s);
    r->has_sol = 1;
    r->data_s += build_s;
    r->solver_s += solve_s;
    r->iterations += r->sol.iterations > 0 ? r->sol.iterations : 0;
    r->has_plan = r->sol.success ? checked_plan(c, &r->sol, theta0, v0, lin, &c->scratch_plan) : 0;
    if (!r->has_plan) break;
    /* copied: the next solve writes the nm_qp's buffers */
    memcpy(c->warm_z, r->sol.x, sizeof(double) * nz);
    memcpy(c->warm_lx, r->sol.lam_x, sizeof(double) * nz);
    memcpy(c->warm_la, r->sol.lam_a, sizeof(double) * rows);
    if (lin_s + r->data_s + r->solver_s > budget_s) break;   /* later iterations could only be later */
  }
}

/* MpcController._judged: the checked plan if it came within the budget, else the fallback plan
 * (the answer's status then says why). Writes the step's plan into c->scratch_plan and the
 * solver's return text into c->solver_return; returns the status. */
static int judged(nm_controller *c, solve_out *r, double solve_s, const double theta0[NM], const double v0[NM],
                  const double theta_m[NM], int projected) {
  const double budget_s = budget_of(c->cfg);
  if (r->has_sol) snprintf(c->solver_return, sizeof c->solver_return, "%s", r->sol.status);
  const int late = r->has_plan && solve_s > budget_s;
  if (late) {   /* sound but too late for its step: the fallback path (DAQP keeps no state to drop) */
    const size_t used = strlen(c->solver_return);
    snprintf(c->solver_return + used, sizeof c->solver_return - used,
             "; solve_time_budget_s = %g s exceeded (%.6g s)", budget_s, solve_s);
  } else if (r->has_plan) {
    memcpy(c->lam_x, r->sol.lam_x, sizeof(double) * c->h->z_size);
    memcpy(c->lam_a, r->sol.lam_a, sizeof(double) * c->h->rows);
    c->shifted_fallbacks = 0;
    return projected ? NM_STATE_PROJECTED : NM_OK;
  }
  const int status = nmc_fallback(c, theta0, v0, theta_m, &c->scratch_plan);
  memset(c->lam_x, 0, sizeof c->lam_x);
  memset(c->lam_a, 0, sizeof c->lam_a);
  return status;
}

/* MpcController.step with what TendonMpc.do_step passes: step_index, the echo and tau_meas are
 * always given (the echo is read only with measurement_delay_steps = ECHO_DELAY). */
void nm_controller_step(nm_controller *c, const nm_step_input *in, nm_step_result *out) {
  const double t_start = nm_now_s();
  const nm_config *cfg = c->cfg;
  const long k = in->step_index;   /* the FMU always gives step_index: no count of its own */
  const int valid = in->state_valid && nm_all_finite(in->theta, NM) && nm_all_finite(in->theta_dot, NM);
  /* a fixed delay is for a plant slot that echoes nothing: its echo inputs are not read */
  nm_echo echo = {0, 0, 0};
  if (cfg->measurement_delay_steps == NM_ECHO_DELAY) {
    echo.present = 1;
    echo.ks = in->applied_step;
    echo.j = in->applied_point;
  }
  nm_point sent;
  const int has_sent = nmc_observe(c, k, in->theta, in->theta_dot, valid, in->tau, echo, &sent);
  if (c->has_last_command && c->sup.fault != NM_FAULT_NONE) {   /* _supervised_step */
    double theta[NM], v[NM];
    nmc_robot_target(c, theta, v);
    nmc_braking_step(c, t_start, k, theta, v, NM_SUPERVISED_STOP, 1, out);
    return;
  }
  if (!valid) {   /* _invalid_input_step: before any command there is nothing to brake from */
    if (!c->has_last_command) {
      static const double zeros[NM];
      nmc_braking_step(c, t_start, k, zeros, zeros, NM_INPUT_INVALID, 0, out);
      return;
    }
    double theta[NM], v[NM];
    nmc_robot_target(c, theta, v);
    nmc_braking_step(c, t_start, k, theta, v, NM_INPUT_INVALID, 1, out);
    return;
  }
  if (c->restart_wait) {   /* after a driver restart: no plan until the robot stands */
    int rest = 1;
    for (int i = 0; i < NM; i++)
      if (!(fabs(in->theta_dot[i]) <= NM_RESTART_REST_TICKS * c->brake_decel * c->cfg->dt)) rest = 0;
    if (echo.present && echo.ks == -1 && !rest) {
      nmc_braking_step(c, t_start, k, in->theta, in->theta_dot, NM_INPUT_INVALID, 0, out);
      return;
    }
    c->restart_wait = 0;
  }
  double theta_m[NM], theta0[NM], v0[NM];
  int projected;
  nmc_start_state(c, in->theta, in->theta_dot, k, echo, has_sent ? &sent : NULL, theta_m, theta0, v0, &projected);
  const double t_lin = nm_now_s();
  nm_lin lin;
  nmc_linearize(c, theta0, v0, &lin);
  double lin_s = nm_now_s() - t_lin;
  solve_out r;
  solve(c, theta0, v0, &lin, lin_s, &r);
  lin_s += r.data_s;
  int status = judged(c, &r, lin_s + r.solver_s, theta0, v0, theta_m, projected);
  const int ok = status <= NM_STATE_PROJECTED;   /* the answer is used (not a fallback) */
  const nm_plan *plan = &c->scratch_plan;
  nm_command raw, stop, command;
  memcpy(raw.theta, plan->theta, sizeof raw.theta);
  memcpy(raw.theta_dot, plan->v, sizeof raw.theta_dot);
  memcpy(raw.theta_ddot, plan->a, sizeof raw.theta_ddot);
  /* a checked answer is finite: the braking step is only needed behind the fallback plans */
  if (!ok) nm_stop_step(&c->bounds, theta0, v0, &stop);
  const double change = nm_shield(&c->bounds, &raw, ok ? &raw : &stop, &command);
  if (ok && change > cfg->feasibility_tol && status < NM_BOUND_REPAIRED) status = NM_BOUND_REPAIRED;
  nmc_finish(c, plan, &command, status, ok, r.has_sol ? c->solver_return : NULL, r.iterations, &lin, lin_s,
             r.solver_s, t_start, theta0, v0, k, 1, out);
}
