/* The supervisor's parameters (controller_spec.supervisor_from_parameters and
 * supervisor.SupervisorConfig.__post_init__), the solver settings the native FMU runs, and the
 * parameter reading and wording the configuration modules share. */
#include <math.h>
#include <string.h>

#include "nm_config_internal.h"
#include "nm_types.h"

/* A parameter the FMU layer does not hold is its mistake: named, once. */
double nm_config_real(nm_config_reader *r, const char *name) {
  double x = 0.0;
  if (r->ok && !nm_values_real(r->v, name, &x)) {
    nm_text_printf(r->t, "parameter %s: expected a Real parameter of that name, got none", name);
    r->ok = 0;
  }
  return x;
}

int nm_config_int(nm_config_reader *r, const char *name) {
  int x = 0;
  if (r->ok && !nm_values_int(r->v, name, &x)) {
    nm_text_printf(r->t, "parameter %s: expected an Integer parameter of that name, got none", name);
    r->ok = 0;
  }
  return x;
}

const char *nm_config_string(nm_config_reader *r, const char *name) {
  const char *s = r->ok ? nm_values_string(r->v, name) : "";
  if (r->ok && s == NULL) {
    nm_text_printf(r->t, "parameter %s: expected a String parameter of that name, got none", name);
    r->ok = 0;
  }
  return s ? s : "";
}

/* "parameter <name>: " of config_from_parameters' wrapping (the field's row of the table). */
void nm_config_at(nm_text *t, const char *parameter) { nm_text_printf(t, "parameter %s: ", parameter); }

/* A finite number > 0 (MpcConfig._check_path's tolerances and period, SupervisorConfig's limits). */
int nm_config_positive(nm_text *t, const char *parameter, const char *field, double value) {
  if (isfinite(value) && value > 0.0) return 1;
  nm_config_at(t, parameter);
  nm_text_printf(t, "%s: expected a finite number > 0, got ", field);
  nm_text_float(t, value);
  return 0;
}

/* SupervisorConfig.__post_init__ (after supervisor_from_parameters' switch check). */
int nm_config_supervisor(nm_config_reader *r, nm_supervisor_config *s) {
  nm_text *t = r->t;
  int sw = nm_config_int(r, "supervisor");
  s->tracking_error_m = nm_config_real(r, "sup_tracking_error");
  s->motor_gap_rad = nm_config_real(r, "sup_motor_gap");
  s->motion_share = nm_config_real(r, "sup_motion_share");
  s->torque_limit_mnm = nm_config_real(r, "sup_torque_limit");
  s->torque_steps = nm_config_int(r, "sup_torque_steps");
  s->echo_age_steps = nm_config_int(r, "sup_echo_age");
  s->stale_rate = nm_config_real(r, "sup_stale_rate");
  if (!r->ok) return 0;
  if (sw != 0 && sw != 1) {
    nm_text_printf(t, "parameter supervisor: expected 1 (on) or 0 (off), got %d", sw);
    return 0;
  }
  s->enabled = sw == 1;
  if (!nm_config_positive(t, "sup_tracking_error", "tracking_error_m", s->tracking_error_m)
      || !nm_config_positive(t, "sup_motor_gap", "motor_gap_rad", s->motor_gap_rad)
      || !nm_config_positive(t, "sup_torque_limit", "torque_limit_mnm", s->torque_limit_mnm))
    return 0;
  const char *steps[2][2] = {{"sup_torque_steps", "torque_steps"}, {"sup_echo_age", "echo_age_steps"}};
  int values[2] = {s->torque_steps, s->echo_age_steps};
  for (int i = 0; i < 2; ++i)
    if (!(1 <= values[i] && values[i] <= 1000)) {
      nm_config_at(t, steps[i][0]);
      nm_text_printf(t, "%s: expected an integer from 1 to 1000 (steps), got %d", steps[i][1], values[i]);
      return 0;
    }
  if (!(isfinite(s->motion_share) && 0 < s->motion_share && s->motion_share <= 1)) {
    nm_config_at(t, "sup_motion_share");
    nm_text_put(t, "motion_share: expected a number in (0, 1], got ");
    nm_text_float(t, s->motion_share);
    return 0;
  }
  if (!(isfinite(s->stale_rate) && 0 < s->stale_rate && s->stale_rate <= 1)) {
    nm_config_at(t, "sup_stale_rate");
    nm_text_put(t, "stale_rate: expected a number in (0, 1], got ");
    nm_text_float(t, s->stale_rate);
    return 0;
  }
  return 1;
}

/* What the Python reference (fmu_controller.mpc.MpcController) accepts but the core cannot run:
 * it has DAQP compiled in and nothing else (solve_path.make_solve_path would take qpOASES for a
 * singular Hessian). */
int nm_config_native_solver(nm_text *t, const char *backend, const char *mode, const nm_config *cfg) {
  if (strcmp(backend, "daqp") != 0) {
    nm_config_at(t, "qp_backend");
    nm_text_put(t, "expected 'daqp' (the controller core solves with DAQP only; the other backends are the Python "
                   "reference's, fmu_controller.mpc.MpcController), got ");
    nm_text_str(t, backend);
    return 0;
  }
  if (strcmp(mode, "rti") != 0) {
    nm_config_at(t, "solver_mode");
    nm_text_put(t, "expected 'rti' (the controller core solves one QP per step; ipopt to convergence is the Python "
                   "reference's, fmu_controller.mpc.MpcController), got ");
    nm_text_str(t, mode);
    return 0;
  }
  double w_a_min = cfg->w_a[0];
  for (int i = 1; i < NM; ++i) w_a_min = cfg->w_a[i] < w_a_min ? cfg->w_a[i] : w_a_min;
  if (!(w_a_min > 0.0)) {
    nm_config_at(t, "w_a");
    nm_text_put(t, "expected weights > 0 (the controller core solves with DAQP only, which needs a positive "
                   "definite Hessian), got ");
    nm_text_floats(t, cfg->w_a, NM, "[", "]");
    return 0;
  }
  if (!(cfg->w_s > 0.0)) {
    nm_config_at(t, "w_s");
    nm_text_put(t, "expected a weight > 0 (the controller core solves with DAQP only, which needs a positive "
                   "definite Hessian), got ");
    nm_text_float(t, cfg->w_s);
    return 0;
  }
  return 1;
}
