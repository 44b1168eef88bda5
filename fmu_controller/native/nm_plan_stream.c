/* Streaming plans to the robot and planning from the point it echoes (the handover point):
 * fmu_controller/plan_stream.py, whose module docstring says why each rule is what it is.
 */
#include <math.h>
#include <string.h>

#include "nm_controller_impl.h"

/* SentPlan.point: (theta, v, xi, increment over the previous point) of point j >= 0; past the
 * stream the robot's braking continuation (safety.brake_ticks). */
void nmc_point(const nm_controller *c, const nm_sent_plan *plan, long j, nm_point *out) {
  const long last = PLAN_POINTS - 1;
  if (j <= last) {
    const double *before = j == 0 ? plan->anchor : plan->theta + (j - 1) * NM;
    for (int i = 0; i < NM; i++) {
      out->theta[i] = plan->theta[j * NM + i];
      out->v[i] = plan->v[j * NM + i];
      out->increment[i] = plan->theta[j * NM + i] - before[i];
    }
    out->xi = plan->xi[j];
    return;
  }
  double before[NM], unused[NM];
  const double *t_last = plan->theta + last * NM, *v_last = plan->v + last * NM;
  nm_brake_ticks(t_last, v_last, c->brake_decel, c->cfg->dt, j - last, out->theta, out->v);
  nm_brake_ticks(t_last, v_last, c->brake_decel, c->cfg->dt, j - last - 1, before, unused);
  out->xi = plan->xi[last];
  for (int i = 0; i < NM; i++) out->increment[i] = out->theta[i] - before[i];
}

/* The ring position of the stored plan of `label`, -1 if none (labels are unique in the store). */
static int sent_slot(const nm_controller *c, long label) {
  for (int i = 0; i < c->sent_count; i++) {
    int slot = (c->sent_head + i) % NM_PLAN_STORE;
    if (c->sent_labels[slot] == label) return slot;
  }
  return -1;
}

/* self._sent.get(label): the stored plan of that label, NULL if none. */
const nm_sent_plan *nmc_sent_get(const nm_controller *c, long label) {
  int slot = sent_slot(c, label);
  return slot < 0 ? NULL : &c->sent[slot];
}

/* PlanStreaming._plausible: whether a robot can be at the echoed point. */
int nmc_plausible(const nm_controller *c, nm_echo echo, const nm_point *sent, const double v_meas[NM]) {
  if (echo.j < PLAN_POINTS) return 1;
  const double slack = c->brake_decel * c->cfg->dt * NM_BRAKE_LAG_TICKS;
  for (int i = 0; i < NM; i++)
    if (!(fabs(v_meas[i]) <= fabs(sent->v[i]) + slack)) return 0;
  return 1;
}

/* PlanStreaming._lookup: 1 and the point the echo names, 0 if no such plan is stored. */
int nmc_lookup(const nm_controller *c, nm_echo echo, nm_point *out) {
  if (!echo.present || echo.j < 0) return 0;
  const nm_sent_plan *plan = nmc_sent_get(c, echo.ks);
  if (plan == NULL) return 0;
  nmc_point(c, plan, echo.j, out);
  return 1;
}

/* PlanStreaming._relabel: the next plan is labelled `label` at least; the lead is read afresh. */
static void relabel(nm_controller *c, long label) {
  c->has_label_ahead = 1;
  c->label_ahead = label;
  c->lead_from = label;
  c->lead_count = c->lead_head = 0;
}

/* PlanStreaming._read_lead: a fresh sample's echoed point as evidence of the robot's lead on the
 * plan clock; LEAD_WINDOW in a row all LEAD_MIN or more relabel by the smallest. */
void nmc_read_lead(nm_controller *c, nm_echo echo) {
  if (echo.j >= PLAN_POINTS || !c->has_last_label || echo.ks < c->lead_from) return;
  if (c->has_lead_clock && echo.ks + echo.j <= c->lead_clock) return;
  c->has_lead_clock = 1;
  c->lead_clock = echo.ks + echo.j;
  if (c->lead_count < NM_LEAD_WINDOW) {
    c->lead_js[(c->lead_head + c->lead_count) % NM_LEAD_WINDOW] = echo.j;
    c->lead_count++;
  } else {
    c->lead_js[c->lead_head] = echo.j;
    c->lead_head = (c->lead_head + 1) % NM_LEAD_WINDOW;
  }
  if (c->lead_count < NM_LEAD_WINDOW) return;
  long least = c->lead_js[0];
  for (int i = 1; i < NM_LEAD_WINDOW; i++)
    if (c->lead_js[i] < least) least = c->lead_js[i];
  if (least < NM_LEAD_MIN) return;
  relabel(c, nm_py_maxl(c->has_label_ahead ? c->label_ahead : 0, c->last_label + 1 + least));
}

/* PlanStreaming._stream_ahead: 1 and the point of the last plan sent at plan clock *clock = the
 * pending label - 1, when a relabelling for the robot's lead put it past the last label; else 0. */
static int stream_ahead(const nm_controller *c, long *clock, nm_point *out) {
  if (!c->has_label_ahead || !c->has_last_label || c->label_ahead - 1 <= c->last_label) return 0;
  const nm_sent_plan *plan = nmc_sent_get(c, c->last_label);
  if (plan == NULL) return 0;
  *clock = c->label_ahead - 1;
  nmc_point(c, plan, *clock - c->last_label, out);
  return 1;
}

/* PlanStreaming._handover: the state this step's plan starts from (plan_stream docstring). */
void nmc_handover(nm_controller *c, const double theta_m[NM], const double v_m[NM], long k, nm_echo echo,
                  const nm_point *sent, double theta_out[NM], double v_out[NM]) {
  if (!c->has_last_command) {
    memcpy(theta_out, theta_m, sizeof(double) * NM);
    memcpy(v_out, v_m, sizeof(double) * NM);
    return;
  }
  const int plan_v = c->cfg->velocity_anchor_plan;
  const double *c_theta = c->last_command.theta, *c_v = c->last_command.theta_dot;
  if (echo.present && echo.ks == -1) {   /* commands sent, none applied yet: the robot stands still */
    for (int i = 0; i < NM; i++) {
      theta_out[i] = theta_m[i] + (c_theta[i] - c->first_anchor[i]);
      v_out[i] = plan_v ? c_v[i] : v_m[i];
    }
    return;
  }
  if (sent == NULL) {   /* no echo, or one naming no stored plan: taken as answering the last command */
    for (int i = 0; i < NM; i++) {
      theta_out[i] = theta_m[i];
      v_out[i] = plan_v ? c_v[i] : v_m[i];
    }
    return;
  }
  long clock;
  nm_point ahead;
  if (stream_ahead(c, &clock, &ahead) && clock >= echo.ks + echo.j) {
    /* the robot leads the plan clock: start where its stream is at the clock it enters this plan */
    const double gain = pow(NM_OFFSET_DECAY_PER_STEP, (double)(clock - (echo.ks + echo.j)));
    c->xi = nm_py_max(c->xi, ahead.xi);
    for (int i = 0; i < NM; i++) {
      theta_out[i] = ahead.theta[i] + gain * (theta_m[i] - sent->theta[i]);
      v_out[i] = plan_v ? ahead.v[i] : ahead.v[i] + gain * (v_m[i] - sent->v[i]);
    }
    return;
  }
  const long last_label = c->has_last_label ? c->last_label : k - 1;
  const long d = last_label - (echo.ks + echo.j);
  if (d == 0) {
    for (int i = 0; i < NM; i++) {
      theta_out[i] = theta_m[i] + (c_theta[i] - sent->theta[i]);
      v_out[i] = plan_v ? c_v[i] : v_m[i] + (c_v[i] - sent->v[i]);
    }
    return;
  }
  if (d > 0) {
    /* Python's float ** int is C's pow (exact for a power of 0.5 down to denormals). */
    const double gain = pow(NM_OFFSET_DECAY_PER_STEP, (double)d);
    for (int i = 0; i < NM; i++) {
      theta_out[i] = c_theta[i] + gain * (theta_m[i] - sent->theta[i]);
      v_out[i] = plan_v ? c_v[i] : c_v[i] + gain * (v_m[i] - sent->v[i]);
    }
    return;
  }
  /* d < 0: the robot ran ahead along the streamed plan; the path parameter never moves back. */
  c->xi = nm_py_max(c->xi, sent->xi);
  relabel(c, echo.ks + echo.j + 1);
  for (int i = 0; i < NM; i++) {
    theta_out[i] = theta_m[i];
    v_out[i] = plan_v ? sent->v[i] : v_m[i];
  }
}

/* PlanStreaming._robot_target: where the robot's target is at the plan clock's next step, for a stop. */
void nmc_robot_target(nm_controller *c, double theta[NM], double v[NM]) {
  if (!c->has_robot_stream || !c->has_last_label) {
    memcpy(theta, c->last_command.theta, sizeof(double) * NM);
    memcpy(v, c->last_command.theta_dot, sizeof(double) * NM);
    return;
  }
  if (c->plans_sent - 1 - c->robot_plan.seq <= NM_STREAM_STOP_AGE) {
    long clock;
    nm_point ahead;
    const int has_ahead = stream_ahead(c, &clock, &ahead);   /* the robot's lead, if one is pending */
    memcpy(theta, has_ahead ? ahead.theta : c->last_command.theta, sizeof(double) * NM);
    memcpy(v, has_ahead ? ahead.v : c->last_command.theta_dot, sizeof(double) * NM);
    return;
  }
  const long at = nm_py_maxl(c->last_label, c->robot_ks + c->robot_j);
  nm_point pt;
  nmc_point(c, &c->robot_plan, at - c->robot_ks, &pt);
  relabel(c, at + 1);
  memcpy(theta, pt.theta, sizeof(double) * NM);
  memcpy(v, pt.v, sizeof(double) * NM);
}

/* PlanStreaming._ahead: the measurement advanced over the last d commands' increments; 0 if none. */
int nmc_ahead(const nm_controller *c, const double theta_m[NM], const double v_m[NM], double theta_out[NM],
              double v_out[NM]) {
  const int d = c->cfg->measurement_delay_steps < c->inc_count ? c->cfg->measurement_delay_steps : c->inc_count;
  if (d <= 0) return 0;
  /* Python's sum(): 0 + the first, then each later one, oldest first. */
  double st[NM] = {0}, sv[NM] = {0};
  for (int r = c->inc_count - d; r < c->inc_count; r++) {
    const int slot = (c->inc_head + r) % NM_MAX_DELAY;
    for (int i = 0; i < NM; i++) {
      st[i] += c->inc_theta[slot][i];
      sv[i] += c->inc_v[slot][i];
    }
  }
  for (int i = 0; i < NM; i++) {
    theta_out[i] = theta_m[i] + st[i];
    v_out[i] = v_m[i] + sv[i];
  }
  return 1;
}

/* PlanStreaming._next_label: the plan-clock label of step k's command. */
long nmc_next_label(nm_controller *c, long k) {
  long label = c->has_last_label ? nm_py_maxl(k, c->last_label + 1) : k;
  if (c->has_label_ahead) {
    label = nm_py_maxl(label, c->label_ahead);
    c->has_label_ahead = 0;
  }
  return label;
}

/* PlanStreaming._keep_sent: store the plan sent as `label` (an OrderedDict: a label already
 * stored moves to the end; the oldest beyond PLAN_STORE are dropped). */
void nmc_keep_sent(nm_controller *c, long label, const double *stream_theta, const double *stream_v,
                   const double *stream_xi, const double anchor[NM], int braking) {
  int slot = sent_slot(c, label);   /* labels only grow, so this is for exactness alone */
  if (slot >= 0) {
    for (int r = (slot - c->sent_head + NM_PLAN_STORE) % NM_PLAN_STORE; r < c->sent_count - 1; r++) {
      int to = (c->sent_head + r) % NM_PLAN_STORE, from = (c->sent_head + r + 1) % NM_PLAN_STORE;
      c->sent[to] = c->sent[from];
      c->sent_labels[to] = c->sent_labels[from];
    }
    c->sent_count--;
  }
  if (c->sent_count == NM_PLAN_STORE) {
    c->sent_head = (c->sent_head + 1) % NM_PLAN_STORE;
    c->sent_count--;
  }
  nm_sent_plan *p = &c->sent[(c->sent_head + c->sent_count) % NM_PLAN_STORE];
  c->sent_labels[(c->sent_head + c->sent_count) % NM_PLAN_STORE] = label;
  c->sent_count++;
  p->label = label;
  memcpy(p->theta, stream_theta, sizeof p->theta);
  memcpy(p->v, stream_v, sizeof p->v);
  memcpy(p->xi, stream_xi, sizeof p->xi);
  memcpy(p->anchor, anchor, sizeof p->anchor);
  p->seq = c->plans_sent;
  c->plans_sent++;
  if (braking) {   /* the robot is taken to follow the stop until an echo says otherwise */
    c->has_robot_stream = 1;
    c->robot_ks = label;
    c->robot_j = 0;
    c->robot_plan = *p;
  }
}

/* PlanStreaming._stream: the PLAN_POINTS points streamed with the command (point 0), inside the
 * bounds and V; past the horizon the plan's coasting (solved) or braking continuation. */
void nmc_stream(const nm_controller *c, const nm_plan *plan, const nm_command *command, int coast,
                double *theta, double *v, double *xi) {
  const int n_plan = c->n < PLAN_POINTS ? c->n : PLAN_POINTS;
  memcpy(theta, plan->theta, sizeof(double) * NM * n_plan);
  memcpy(v, plan->v, sizeof(double) * NM * n_plan);
  memcpy(theta, command->theta, sizeof(double) * NM);
  memcpy(v, command->theta_dot, sizeof(double) * NM);
  nm_viable_stream(&c->bounds, n_plan, theta, v);
  for (int j = n_plan; j < PLAN_POINTS; j++) {
    const double *t_prev = theta + (j - 1) * NM, *v_prev = v + (j - 1) * NM;
    if (coast) {
      nm_coast_step(&c->bounds, t_prev, v_prev, theta + j * NM, v + j * NM);
    } else {
      nm_command cmd;
      nm_stop_step(&c->bounds, t_prev, v_prev, &cmd);
      memcpy(theta + j * NM, cmd.theta, sizeof(double) * NM);
      memcpy(v + j * NM, cmd.theta_dot, sizeof(double) * NM);
    }
  }
  memcpy(xi, plan->xi, sizeof(double) * n_plan);
  /* self._xi is still the step's start here: the path goes on at this step's rate. */
  const double rate = coast ? plan->xi[0] - c->xi : 0.0;
  const double r = nm_py_max(rate, 0.0);
  for (int j = n_plan; j < PLAN_POINTS; j++)
    xi[j] = nm_np_min(plan->xi[n_plan - 1] + r * (double)(j - n_plan + 1), 1.0);
}
