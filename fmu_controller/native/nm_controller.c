/* The MPC controller's step (fmu_controller/mpc.py, MpcController; its module docstring says
 * what one step does and why). Built once in nm_controller_create, then one nm_controller_step
 * per 10 ms with no allocation. The plan store and handover are in nm_plan_stream.c, the
 * measurement intake in nm_intake.c, the fallbacks in nm_fallback.c.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#ifdef _WIN32
#include <windows.h>
#else
#include <time.h>
#endif

#include "nm_controller_impl.h"

/* time.perf_counter's part in mpc.py: a clock that never jumps (the step's timings and budget).
 * Windows: the performance counter (mingw's clock_gettime would need libwinpthread-1.dll). */
double nm_now_s(void) {
#ifdef _WIN32
  LARGE_INTEGER count, frequency;
  QueryPerformanceCounter(&count);
  QueryPerformanceFrequency(&frequency);
  return (double)count.QuadPart / (double)frequency.QuadPart;
#else
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#endif
}

/* mpc_build.shift_index: shifts stage-major groups (size per stage, n stages) by one stage. */
static int shift_index(const int *sizes, int groups, int n, int *out) {
  int m = 0, start = 0;
  for (int g = 0; g < groups; g++) {
    for (int k = 0; k < n; k++) {
      const int src = k + 1 < n - 1 ? k + 1 : n - 1;
      for (int e = 0; e < sizes[g]; e++) out[m++] = start + src * sizes[g] + e;
    }
    start += sizes[g] * n;
  }
  return m;
}

/* MpcController.reset(0.0). */
static void controller_reset(nm_controller *c) {
  c->xi = 0.0;
  c->xi_measured = c->xi;
  c->has_plan = 0;
  memset(c->lam_x, 0, sizeof c->lam_x);
  memset(c->lam_a, 0, sizeof c->lam_a);
  c->has_last_command = 0;
  c->shifted_fallbacks = 0;
  c->inc_count = c->inc_head = 0;
  c->sent_count = c->sent_head = 0;
  c->first_xi = c->xi;
  c->has_last_label = 0;
  c->has_robot_stream = 0;
  c->plans_sent = 0;
  c->has_label_ahead = 0;
  c->lead_count = c->lead_head = 0;
  c->has_lead_clock = 0;
  c->lead_from = -1;
  c->echo_seen = 0;
  c->restart_wait = 0;
  nm_supervisor_reset(&c->sup);
}

nm_controller *nm_controller_create(const nm_config *cfg, const nm_torque_model *model, char *err, size_t err_len) {
  return nm_controller_create_with(cfg, model, NULL, err, err_len);
}

/* MpcController.__init__ for the DAQP solve path: everything built once. */
nm_controller *nm_controller_create_with(const nm_config *cfg, const nm_torque_model *model, const nm_horizon *extra,
                                         char *err, size_t err_len) {
  const int n = cfg->horizon;
  if (n > NM_MAX_N) {
    snprintf(err, err_len, "horizon: expected at most %d (the controller core's buffers), got %d", NM_MAX_N, n);
    return NULL;
  }
  const nm_horizon *h = n >= 1 ? nm_horizon_find(n) : NULL;
  if (h == NULL && extra != NULL && extra->n == n) h = extra;
  if (h == NULL) {   /* named with the horizons there are, so the message says what to choose */
    char built[128] = "";
    size_t used = 0;
    for (int i = 0; i < nm_horizon_count && used < sizeof built; i++)
      used += (size_t)snprintf(built + used, sizeof built - used, "%s%d", i ? ", " : "", nm_horizon_list[i]);
    snprintf(err, err_len, "horizon: expected one of the horizons this FMU was built for (%s), got %d", built, n);
    return NULL;
  }
  if (h->z_size > NM_Z_PER_STAGE * n || h->rows > NM_ROWS_PER_STAGE * n) {  /* a layout the buffers do not fit */
    snprintf(err, err_len, "horizon N = %d: its QP has %d variables and %d rows, the core's buffers %d and %d", n,
             h->z_size, h->rows, NM_Z_PER_STAGE * n, NM_ROWS_PER_STAGE * n);
    return NULL;
  }
  if (cfg->posture_points < 2 || cfg->posture == NULL) {
    snprintf(err, err_len, "posture_reference: expected shape (G >= 2, %d), got %d rows", NM, cfg->posture_points);
    return NULL;
  }
  nm_controller *c = calloc(1, sizeof *c);
  if (c == NULL) {
    snprintf(err, err_len, "controller: out of memory");
    return NULL;
  }
  c->cfg = cfg;
  c->model = model;
  c->h = h;
  c->n = n;
  nm_supervisor_init(&c->sup, &cfg->supervisor, &cfg->path, cfg->dt);
  nm_bounds *b = &c->bounds;
  for (int i = 0; i < NM; i++) {
    b->theta_min[i] = cfg->theta_min[i]; b->theta_max[i] = cfg->theta_max[i];
    b->v_min[i] = cfg->v_min[i]; b->v_max[i] = cfg->v_max[i];
    b->a_min[i] = cfg->a_min[i]; b->a_max[i] = cfg->a_max[i];
    b->c_up[i] = cfg->c_up[i]; b->c_low[i] = cfg->c_low[i];
  }
  b->dt = cfg->dt;
  nm_bounds_derive(b);
  c->brake_decel = nm_brake_decel(b);
  const double dt = cfg->dt;
  for (int k = 1; k <= n; k++) {   /* mpc_problem.condensing_matrices */
    for (int j = 0; j < n; j++) {
      const int below = j < k;
      c->c_theta[(k - 1) * n + j] = below ? ((double)k - (double)j - 0.5) * dt * dt : 0.0;
      c->c_v[(k - 1) * n + j] = below ? dt : 0.0;
      c->c_xi[(k - 1) * n + j] = below ? 1.0 : 0.0;
    }
    c->free_steps[k - 1] = dt * (double)k;
  }
  c->xi_rate = dt / cfg->path_period_s;
  c->p = calloc((size_t)h->p.size, sizeof(double));
  c->check_in = calloc((size_t)h->check_in.size, sizeof(double));
  c->check_out = calloc((size_t)h->check_out.size, sizeof(double));
  c->posture_step = calloc((size_t)(cfg->posture_points - 1) * NM, sizeof(double));
  c->qp = nm_qp_create(h, dt, cfg->c_up, cfg->c_low, cfg->qp_max_iter);
  if (!c->p || !c->check_in || !c->check_out || !c->posture_step || !c->qp) {
    snprintf(err, err_len, "controller: out of memory building horizon N = %d", n);
    nm_controller_free(c);
    return NULL;
  }
  /* answer_check.input_buffer: BOUND_INPUTS in their order */
  double *q = c->check_in + h->check_in.bounds;
  const double *bound_parts[10] = {cfg->theta_min, cfg->theta_max, cfg->v_min, cfg->v_max, cfg->a_min, cfg->a_max,
                                   cfg->c_up, cfg->c_low, cfg->tau_min, cfg->tau_max};
  for (int g = 0; g < 10; g++) {
    const int size = g < 8 ? NM : NT;
    memcpy(q, bound_parts[g], sizeof(double) * size);
    q += size;
  }
  *q = dt / cfg->path_period_s;
  /* mpc_problem.config_parameters: CONFIG_PARAMETERS in their order */
  double *t = c->p + h->p.config;
#define PUT(src, size) do { memcpy(t, (src), sizeof(double) * (size)); t += (size); } while (0)
  PUT(cfg->w_p, 3); *t++ = cfg->w_s; PUT(cfg->w_t, NT); PUT(cfg->w_a, NM); PUT(cfg->w_sigma, NT);
  *t++ = cfg->posture_weight; *t++ = cfg->s_ref; *t++ = cfg->path_period_s;
  PUT(cfg->theta_min, NM); PUT(cfg->theta_max, NM); PUT(cfg->v_min, NM); PUT(cfg->v_max, NM);
  PUT(cfg->a_min, NM); PUT(cfg->a_max, NM); PUT(cfg->tau_min, NT); PUT(cfg->tau_max, NT);
  PUT(cfg->c_up, NM); PUT(cfg->c_low, NM);
#undef PUT
  for (int i = 0; i < NM; i++) t[i] = 0.5 * (cfg->theta_max[i] - cfg->theta_min[i]);
  for (int r = 0; r + 1 < cfg->posture_points; r++)
    for (int i = 0; i < NM; i++)
      c->posture_step[r * NM + i] = cfg->posture[(r + 1) * NM + i] - cfg->posture[r * NM + i];
  const int z_sizes[3] = {NM, 1, NT}, row_sizes[6] = {NM, NM, NM, NM, NT, NT};
  shift_index(z_sizes, 3, n, c->z_shift);
  shift_index(row_sizes, 6, n, c->row_shift);
  controller_reset(c);
  return c;
}

/* What nm_controller_create made (the config and the model are the caller's). */
void nm_controller_free(nm_controller *c) {
  if (c == NULL) return;
  if (c->qp) nm_qp_free(c->qp);
  free(c->p);
  free(c->check_in);
  free(c->check_out);
  free(c->posture_step);
  free(c);
}

/* MpcController.bounds and .brake_decel (the FMU layer's held command and brake_decel output). */
const nm_bounds *nm_controller_bounds(const nm_controller *c) { return &c->bounds; }
double nm_controller_brake_decel(const nm_controller *c) { return c->brake_decel; }

/* MpcController._linearize (the compiled networks' linearization). */
void nmc_linearize(const nm_controller *c, const double theta[NM], const double v[NM], nm_lin *lin) {
  nm_torque_linearize(c->model, theta, v, lin->tau, lin->mp, lin->mv);
}

/* MpcController._torques: tau0 + (theta - theta0) M_p' + (v - v0) M_v' (numpy's matmul: BLAS
 * may sum the five products in another order, the last bits then differ). */
static void plan_torques(const nm_controller *c, const nm_plan *plan, const nm_lin *lin, double *tau) {
  for (int k = 0; k < c->n; k++) {
    for (int t = 0; t < NT; t++) {
      double dp = 0.0, dv = 0.0;
      for (int i = 0; i < NM; i++) dp += (plan->theta[k * NM + i] - plan->theta0[i]) * lin->mp[t * NM + i];
      for (int i = 0; i < NM; i++) dv += (plan->v[k * NM + i] - plan->v0[i]) * lin->mv[t * NM + i];
      tau[k * NT + t] = lin->tau[t] + dp + dv;
    }
  }
}

/* MpcController._finish: the step's result; a sent command becomes the plan to shift, the state
 * to brake from and a stored stream. solver_return NULL: no solve (""). */
void nmc_finish(nm_controller *c, const nm_plan *plan, const nm_command *command, int status, int ok,
                const char *solver_return, int iterations, const nm_lin *lin, double lin_s, double solver_s,
                double t_start, const double anchor_theta[NM], const double anchor_v[NM], long k, int command_valid,
                nm_step_result *out) {
  const int n = c->n;
  double tau_own[NM_MAX_N * NT], tau_net[NM_MAX_N * NT];
  const double *tau_lin = plan->tau_lin;
  if (!plan->has_tau_lin) {
    plan_torques(c, plan, lin, tau_own);
    tau_lin = tau_own;
  }
  nm_torque_plan(c->model, n, plan->theta, plan->v, tau_net);
  double lin_err = fabs(tau_lin[0] - tau_net[0]);   /* np.max: NaN propagates */
  for (int m = 1; m < n * NT; m++) lin_err = nm_np_max(lin_err, fabs(tau_lin[m] - tau_net[m]));
  double stream_xi[PLAN_POINTS];
  /* past the horizon a solved plan coasts; a braking plan goes on braking */
  nmc_stream(c, plan, command, ok, out->stream_theta, out->stream_theta_dot, stream_xi);
  const long label = nmc_next_label(c, k);
  double slack = plan->sigma[0];
  for (int m = 1; m < n * NT; m++) slack = nm_np_max(slack, plan->sigma[m]);
  out->s0 = plan->s[0];
  memcpy(out->tau_pred, tau_lin, sizeof out->tau_pred);
  if (command_valid) {   /* a command not sent is neither a plan to shift nor a state to brake from */
    c->has_last_label = 1;
    c->last_label = label;
    if (!c->has_last_command) {
      memcpy(c->first_anchor, anchor_theta, sizeof c->first_anchor);
      c->first_xi = c->xi;
    }
    if (plan != &c->plan) c->plan = *plan;
    c->has_plan = 1;
    c->last_command = *command;
    c->has_last_command = 1;
    c->xi = plan->xi[0];
    int slot;
    if (c->inc_count < NM_MAX_DELAY) {
      slot = (c->inc_head + c->inc_count) % NM_MAX_DELAY;
      c->inc_count++;
    } else {   /* deque(maxlen): the oldest goes */
      slot = c->inc_head;
      c->inc_head = (c->inc_head + 1) % NM_MAX_DELAY;
    }
    for (int i = 0; i < NM; i++) {
      c->inc_theta[slot][i] = command->theta[i] - anchor_theta[i];
      c->inc_v[slot][i] = command->theta_dot[i] - anchor_v[i];
    }
    nmc_keep_sent(c, label, out->stream_theta, out->stream_theta_dot, stream_xi, anchor_theta,
                  status == NM_SUPERVISED_STOP || status == NM_INPUT_INVALID);
  }
  out->command_valid = command_valid;
  out->command = *command;
  out->xi = c->xi;
  out->xi_measured = c->xi_measured;
  out->slack_max = slack;
  out->lin_err_max = lin_err;
  out->status = status;
  out->iterations = iterations;
  out->cmd_step = label;
  out->fault = c->sup.fault;
  out->fault_reason = c->sup.reason;
  int stopped = 1;
  for (int i = 0; i < NM; i++) stopped = stopped && command->theta_dot[i] == 0.0;
  out->halted = c->sup.fault != NM_FAULT_NONE && stopped;
  if (solver_return == NULL) {
    c->solver_return[0] = '\0';
  } else if (solver_return != c->solver_return) {
    snprintf(c->solver_return, sizeof c->solver_return, "%s", solver_return);
  }
  out->solver_return = c->solver_return;
  out->linearization_s = lin_s;
  out->solver_s = solver_s;
  out->total_s = nm_now_s() - t_start;
}
