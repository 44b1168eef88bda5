/* Stand-ins for the modules the FMI layer calls, only so that it links in a test: each section
 * is compiled in when its module is absent (-DNM_STUB_CONFIG, -DNM_STUB_TORQUE, -DNM_STUB_PATH,
 * -DNM_STUB_CONTROLLER). Their numbers are simple functions of the inputs (test_native_fmu.py
 * computes the same ones), so a test can see that every output lands in the right variable. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_types.h"

#ifdef NM_STUB_CONFIG
int nm_config_from_values(const nm_values *values, nm_config *cfg, char *err, size_t err_len) {
  static const char *motors[NM] = {"R", "e1", "e2", "W", "j1"};
  memset(cfg, 0, sizeof *cfg);
  if (!nm_values_int(values, "N", &cfg->horizon) || cfg->horizon < 1) {
    snprintf(err, err_len, "parameter N: expected an integer >= 1, got %d", cfg->horizon);
    return 0;
  }
  for (int i = 0; i < NM; i++) {
    char name[32];
    snprintf(name, sizeof name, "theta_max_%s", motors[i]);
    if (!nm_values_real(values, name, &cfg->theta_max[i])) return 0;
    cfg->theta_min[i] = -cfg->theta_max[i];
  }
  const char *shape = nm_values_string(values, "path_shape");
  if (!shape || strcmp(shape, "circle")) {
    snprintf(err, err_len, "parameter path_shape: expected circle, got '%s' (100%% sure)", shape ? shape : "");
    return 0;
  }
  cfg->dt = 0.01;
  return 1;
}
void nm_config_free(nm_config *cfg) { (void)cfg; }
#endif

#ifdef NM_STUB_TORQUE
int nm_torque_load(const char *path, nm_torque_model *model, char *err, size_t err_len) {
  FILE *f = fopen(path, "rb");
  if (!f) {
    snprintf(err, err_len, "cannot read torque model %s", path);
    return 0;
  }
  fclose(f);
  memset(model, 0, sizeof *model);
  return 1;
}
void nm_torque_free(nm_torque_model *model) { (void)model; }
#endif

#ifdef NM_STUB_PATH
void nm_path_point(const nm_path *path, double xi, double p[3]) {
  (void)path;
  p[0] = xi;
  p[1] = 2.0 * xi;
  p[2] = 3.0 * xi;
}
#endif

#ifdef NM_STUB_CONTROLLER
struct nm_controller {
  nm_bounds bounds;
  char reason[64];
};

nm_controller *nm_controller_create(const nm_config *cfg, const nm_torque_model *model, char *err, size_t err_len) {
  (void)model; (void)err; (void)err_len;
  nm_controller *c = calloc(1, sizeof *c);
  if (!c) return NULL;
  memcpy(c->bounds.theta_min, cfg->theta_min, sizeof c->bounds.theta_min);
  memcpy(c->bounds.theta_max, cfg->theta_max, sizeof c->bounds.theta_max);
  return c;
}
nm_controller *nm_controller_create_with(const nm_config *cfg, const nm_torque_model *model, const nm_horizon *extra,
                                         char *err, size_t err_len) {
  (void)extra;
  return nm_controller_create(cfg, model, err, err_len);
}
void nm_controller_free(nm_controller *c) { free(c); }
const nm_bounds *nm_controller_bounds(const nm_controller *c) { return &c->bounds; }
double nm_controller_brake_decel(const nm_controller *c) { (void)c; return 42.5; }

/* k = step_index: command valid from a valid state, theta = theta_meas + k/1000 + i/10,
 * stream point j: theta + j, fallback status at k % 4 == 3, a fault from k == 6. */
void nm_controller_step(nm_controller *c, const nm_step_input *in, nm_step_result *out) {
  long k = in->step_index;
  memset(out, 0, sizeof *out);
  out->command_valid = in->state_valid;
  for (int i = 0; i < NM; i++) {
    out->command.theta[i] = in->theta[i] + k / 1000.0 + i / 10.0;
    out->command.theta_dot[i] = in->theta_dot[i] * 2.0 + i;
    out->command.theta_ddot[i] = -in->theta_dot[i] + 0.5 * i;
    for (int j = 0; j < PLAN_POINTS; j++) {
      out->stream_theta[j * NM + i] = out->command.theta[i] + j;
      out->stream_theta_dot[j * NM + i] = out->command.theta_dot[i] - j;
    }
  }
  for (int i = 0; i < NT; i++) out->tau_pred[i] = in->tau[i] * 3.0 + in->applied_point;
  out->s0 = 0.25 + k;
  out->xi = 0.001 * k;
  out->xi_measured = 0.0005 * k + in->applied_step;
  out->slack_max = 1.5 * k;
  out->lin_err_max = 2.5 * k;
  out->total_s = 0.002 * k;
  out->solver_s = 0.001 * k;
  out->status = k % 4 == 3 ? NM_FALLBACK_SHIFTED : NM_OK;
  out->iterations = (int)(k % 5);
  out->cmd_step = k;
  out->fault = k >= 6 ? NM_FAULT_TORQUE : NM_FAULT_NONE;
  snprintf(c->reason, sizeof c->reason, k >= 6 ? "torque 95%% at t = %ld" : "", k);
  out->fault_reason = c->reason;
  out->halted = k >= 8;
}
#endif
