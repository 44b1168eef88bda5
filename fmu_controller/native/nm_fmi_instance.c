/* The lifecycle of a TendonMpcNative instance, the same under both FMI layers.
 *
 * Follows fmu_controller/tendon_mpc_fmu.py (TendonMpc) as our Python FMU library runs it
 * (cosim/packaging/fmu_binary/fmi2_pyslave.c), so an importer sees the same statuses, messages
 * and values from the Python and the native FMUs: exitInitializationMode builds the configuration,
 * loads the torque model and creates the controller, a rejection failing the call with an error
 * and the message "TendonMpc initialization rejected: ..."; doStep refuses as
 * plant_models.fixed_step.refuse_step does and otherwise runs one controller step and writes the
 * outputs as TendonMpc.do_step. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_fmi_instance.h"
#include "nm_text.h"

#define MODEL_FILE_NAME "torque_ann.npz"   /* the shipped model, in the FMU's resources folder */

/* What exitInitializationMode built, released (also what a rejected one had built so far). */
static void release_controller(nm_instance *in) {
  if (in->controller) nm_controller_free(in->controller);
  in->controller = NULL;
  if (in->have_model) nm_torque_free(&in->model);
  in->have_model = 0;
  if (in->have_config) nm_config_free(&in->config);
  in->have_config = 0;
}

/* TendonMpc.__init__ (pythonfmu runs it at instantiate and reset). */
int nm_instance_reset(nm_instance *in) {
  release_controller(in);
  in->time = 0.0;
  snprintf(in->rejected, sizeof in->rejected, "TendonMpc is not initialized");
  return nm_fmi_values_init(&in->values);
}

int nm_instance_init(nm_instance *in, const char *name, char *resources, nm_emit_fn emit, int logging_on) {
  in->name = strdup(name ? name : "TendonMpcNative");
  in->resources = resources;
  in->emit = emit;
  in->logging_on = logging_on;
  return in->name && in->resources && nm_instance_reset(in);
}

void nm_instance_release(nm_instance *in) {
  if (!in) return;
  release_controller(in);
  nm_fmi_values_free(&in->values);
  free(in->name);
  free(in->resources);
  in->name = in->resources = NULL;
}

/* reject_initialization under our library: fmi2Error, the message logged after the method's name
 * (fmi2_pyslave.c log_exception of an exception with fmi_plain_message). */
static int reject(nm_instance *in, const char *message) {
  release_controller(in);
  snprintf(in->rejected, sizeof in->rejected, "TendonMpc initialization rejected: %s", message);
  char text[sizeof in->rejected + 32];
  snprintf(text, sizeof text, "exit_initialization_mode: %s", in->rejected);
  nm_fmi_log(in, NM_FMI_ERROR, text);
  return NM_FMI_ERROR;
}

/* TendonMpc._write_reference */
static void write_reference(nm_instance *in, double xi) {
  double *o = in->values.real;
  o[NM_R_xi] = xi;
  nm_path_point(&in->config.path, xi, &o[NM_R_p_ref_x]);
}

/* TendonMpc.exit_initialization_mode. nm_config_from_values checks the supervisor's parameters
 * with the others, before the model is loaded: with both a bad supervisor parameter and a bad
 * model_file the message names the parameter where Python names the file. */
int nm_instance_exit_initialization(nm_instance *in) {
  release_controller(in);
  char err[NM_ERR_LEN], msg[NM_ERR_LEN + 32];
  memset(&in->config, 0, sizeof in->config);
  if (!nm_config_from_values(&in->values, &in->config, err, sizeof err)) return reject(in, err);
  in->have_config = 1;
  const char *model_file = nm_values_string(&in->values, "model_file");
  char shipped[4096];
  if (!model_file || !model_file[0]) {
    snprintf(shipped, sizeof shipped, "%s/%s", in->resources, MODEL_FILE_NAME);
    model_file = shipped;
  }
  memset(&in->model, 0, sizeof in->model);
  if (!nm_torque_load(model_file, &in->model, err, sizeof err)) {
    snprintf(msg, sizeof msg, "parameter model_file: %s", err);
    return reject(in, msg);
  }
  in->have_model = 1;
  in->controller = nm_controller_create_with(&in->config, &in->model, in->extra_horizon, err, sizeof err);
  if (!in->controller) return reject(in, err);
  /* Until the first step the command holds the measured position, clipped into the bounds (0
   * if any is not finite), flagged as no command: the robot holds wherever it stands. */
  const nm_bounds *b = nm_controller_bounds(in->controller);
  double *o = in->values.real;
  const double *theta = &o[NM_R_theta_R];
  int finite = 1;
  for (int i = 0; i < NM; i++) finite = finite && isfinite(theta[i]);
  for (int i = 0; i < NM; i++) {
    double held = finite ? theta[i] : 0.0;
    o[NM_R_theta_cmd_R + i] = fmin(fmax(held, b->theta_min[i]), b->theta_max[i]);  /* np.clip */
  }
  for (int j = 0; j < PLAN_POINTS - 1; j++)
    memcpy(&o[NM_R_plan_theta_R_1 + j * NM], &o[NM_R_theta_cmd_R], NM * sizeof(double));
  o[NM_R_brake_decel] = nm_controller_brake_decel(in->controller);
  write_reference(in, 0.0);
  memcpy(&o[NM_R_p_ref_meas_x], &o[NM_R_p_ref_x], 3 * sizeof(double));
  return NM_FMI_OK;
}

/* math.isclose(a, b, rel_tol=rel, abs_tol=0.0), CPython's order of tests. */
static int is_close(double a, double b, double rel) {
  if (a == b) return 1;
  if (isinf(a) || isinf(b)) return 0;
  double diff = fabs(b - a);
  return diff <= fabs(rel * b) || diff <= fabs(rel * a);
}

/* plant_models.fixed_step.refuse_step as TendonMpc.do_step meets it (plant_models.fmi_failure
 * refused_step): a no-op step logged at status ok and taken; any other refusal fails the step with
 * an error, its message logged as our Python FMU library logs the StepFailed raised
 * ("do_step: <message>"). An error, not a discard, as FMI 2.0.4 (4.2.2, fmi2DoStep) words them:
 * "fmi2Discard - if the slave computed successfully only a subinterval of the communication
 * step", "fmi2Error - the communication step could not be carried out at all": a refused step
 * computes nothing, and no shorter one would be taken (FMI 3.0's fmi3DoStep alike). -1: the step
 * may run. */
static int refused(nm_instance *in, double t, double h) {
  char ts[40], hs[40], msg[NM_ERR_LEN + 256];
  nm_float_repr(t, ts, sizeof ts);
  nm_float_repr(h, hs, sizeof hs);
  if (!in->controller) {
    snprintf(msg, sizeof msg, "do_step: %s; step at t = %s s refused", in->rejected[0] ? in->rejected : "not initialised",
             ts);
    nm_fmi_log(in, NM_FMI_ERROR, msg);
    return NM_FMI_ERROR;
  }
  if (0.0 <= h && h <= NM_NOOP_STEP_S) {
    snprintf(msg, sizeof msg, "step_size %s s at t = %s s is at most %s s (an importer's rounding): taken as a no-op",
             hs, ts, NM_NOOP_STEP_S_TEXT);
    nm_fmi_log(in, NM_FMI_OK, msg);
    return NM_FMI_OK;
  }
  if (!is_close(h, NM_STEP_S, 1e-9)) {
    snprintf(msg, sizeof msg, "do_step: step_size: expected %s s (the controller's fixed step), got %s s; step at "
             "t = %s s refused", NM_STEP_S_TEXT, hs, ts);
    nm_fmi_log(in, NM_FMI_ERROR, msg);
    return NM_FMI_ERROR;
  }
  return -1;
}

/* TendonMpc.do_step */
int nm_instance_do_step(nm_instance *in, double t, double h) {
  int refusal = refused(in, t, h);
  if (refusal >= 0) return refusal;
  /* int(round(t / h)): round half to even, as nearbyint in the default rounding mode */
  double k = nearbyint(t / h);
  if (!isfinite(k) || fabs(k) > 9.0e15) {
    nm_fmi_log(in, NM_FMI_ERROR, "do_step: the step index round(current_time / step_size) is not a finite integer");
    return NM_FMI_ERROR;
  }
  nm_values *v = &in->values;
  double *o = v->real;
  nm_step_input s;
  memcpy(s.theta, &o[NM_R_theta_R], NM * sizeof(double));
  memcpy(s.theta_dot, &o[NM_R_theta_dot_R], NM * sizeof(double));
  memcpy(s.tau, &o[NM_R_tau_R], NT * sizeof(double));
  s.state_valid = v->boolean[NM_B_state_valid];
  s.applied_step = v->integer[NM_I_applied_step];
  s.applied_point = v->integer[NM_I_applied_point];
  s.step_index = (long)k;
  nm_step_result *r = &in->result;
  nm_controller_step(in->controller, &s, r);
  v->boolean[NM_B_cmd_valid] = r->command_valid != 0;
  if (r->command_valid) {  /* otherwise the held outputs stay (the robot ignores them anyway) */
    memcpy(&o[NM_R_theta_cmd_R], r->command.theta, NM * sizeof(double));
    memcpy(&o[NM_R_theta_dot_cmd_R], r->command.theta_dot, NM * sizeof(double));
    memcpy(&o[NM_R_theta_ddot_cmd_R], r->command.theta_ddot, NM * sizeof(double));
    memcpy(&o[NM_R_plan_theta_R_1], &r->stream_theta[NM], (PLAN_POINTS - 1) * NM * sizeof(double));
    memcpy(&o[NM_R_plan_theta_dot_R_1], &r->stream_theta_dot[NM], (PLAN_POINTS - 1) * NM * sizeof(double));
  }
  memcpy(&o[NM_R_tau_pred_R], r->tau_pred, NT * sizeof(double));
  o[NM_R_s] = r->s0;
  o[NM_R_slack_max] = r->slack_max;
  o[NM_R_lin_err_max] = r->lin_err_max;
  o[NM_R_solve_time] = 1e3 * r->total_s;
  o[NM_R_qp_time] = 1e3 * r->solver_s;
  write_reference(in, r->xi);
  nm_path_point(&in->config.path, r->xi_measured, &o[NM_R_p_ref_meas_x]);
  v->integer[NM_I_cmd_step] = (int)r->cmd_step;
  v->integer[NM_I_status] = r->status;
  const char *reason = r->fault_reason ? r->fault_reason : "";
  if (r->fault && !v->integer[NM_I_fault]) {  /* once: the fault is latched */
    char msg[NM_ERR_LEN + 32];
    snprintf(msg, sizeof msg, "supervised stop: %s", reason);
    nm_fmi_log(in, NM_FMI_WARNING, msg);
  }
  v->integer[NM_I_fault] = r->fault;
  if (strcmp(v->string[NM_S_fault_reason], reason) && !nm_fmi_set_string_slot(v, NM_S_fault_reason, reason)) {
    nm_fmi_log(in, NM_FMI_ERROR, "do_step: out of memory for fault_reason");
    return NM_FMI_ERROR;
  }
  v->boolean[NM_B_halted] = r->halted != 0;
  v->integer[NM_I_iterations] = r->iterations;
  if (r->status >= NM_FALLBACK_SHIFTED && r->command_valid) v->integer[NM_I_fallback_count] += 1;
  in->time = t + h;
  return NM_FMI_OK;
}

