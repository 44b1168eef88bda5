/* The supervisor's parameters (controller_spec.supervisor_from_parameters; SupervisorConfig's
 * field checks are the generated nm_config_table.c's), the solver settings the native FMU runs,
 * and the parameter reading and wording the configuration modules share. */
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

int nm_config_one_of(const char *s, const char *const *choices, int n) {
  for (int i = 0; i < n; ++i)
    if (strcmp(s, choices[i]) == 0) return 1;
  return 0;
}

/* supervisor_from_parameters: the switch, then SupervisorConfig's field checks. */
int nm_config_supervisor(nm_text *t, const nm_params *p, nm_supervisor_config *s) {
  if (p->enabled != 0 && p->enabled != 1) {
    nm_text_printf(t, "parameter supervisor: expected 1 (on) or 0 (off), got %d", p->enabled);
    return 0;
  }
  if (!nm_params_check_supervisor(t, p)) return 0;
  nm_params_supervisor(p, s);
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
