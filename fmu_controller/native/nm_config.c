/* The configuration from the FMU's parameters: fmu_controller/controller_spec.py
 * config_from_parameters and supervisor_from_parameters, with the checks and derivations of
 * mpc_config.MpcConfig.__post_init__ and supervisor.SupervisorConfig.__post_init__ in their order,
 * every message worded as Python's str(exc). Reading the parameters and each field's own check
 * are the generated nm_config_table.c's (fmu_controller/native_config_table.py); what relates
 * fields is here; the path is nm_config_path.c's. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "nm_config_internal.h"
#include "nm_constants.h"
#include "nm_types.h"


static void fill(double *out, int n, double value) {
  for (int i = 0; i < n; ++i) out[i] = value;
}

/* One weight: its FMU value (a scalar) unless the preset sets it, because it is at its default. */
typedef struct {
  int n;           /* entries held: 1 (a scalar, from the FMU or the preset) or the field's size */
  double x[6];
} weight;

static weight weight_from(double fmu, double fallback, int preset_n, const double *preset) {
  weight w = {1, {fmu}};
  if (fmu == fallback && preset_n > 0) {
    w.n = preset_n;
    memcpy(w.x, preset, (size_t)preset_n * sizeof(double));
  }
  return w;
}

/* mpc_config._vector for a weight, then _check_weights' sign: 0 with the message on failure.
 * A preset's weights are finite (native_presets checks them at build), so a non-finite one is
 * the FMU's scalar, reported as the whole field. */
static int weight_vector(nm_text *t, const char *field, const weight *w, int size, double *out) {
  if (w->n == 1) fill(out, size, w->x[0]);
  else memcpy(out, w->x, (size_t)size * sizeof(double));
  if (!isfinite(w->x[0])) {
    nm_config_at(t, field);
    nm_text_printf(t, "%s: expected finite values, got ", field);
    nm_text_float(t, w->x[0]);
    return 0;
  }
  for (int i = 0; i < size; ++i)
    if (out[i] < 0.0) {
      nm_config_at(t, field);
      nm_text_printf(t, "%s: expected weights >= 0, got ", field);
      nm_text_floats(t, out, size, "[", "]");
      return 0;
    }
  return 1;
}

/* MpcConfig._check_bounds for one pair whose lower bound is mirrored (the FMU sets no lower
 * bound): lo = -hi, every lo[i] < hi[i], the fault the upper bound's parameter. */
static int bound_pair(nm_text *t, const char *stem, const char *unit, const char *parameter_of_index[],
                      const char *parameter, double *hi, double *lo, int size) {
  for (int i = 0; i < size; ++i) lo[i] = -hi[i];
  for (int i = 0; i < size; ++i)
    if (!(lo[i] < hi[i])) {
      nm_config_at(t, parameter_of_index ? parameter_of_index[i] : parameter);
      nm_text_printf(t, "%s_min%s[%d]: expected below %s_max%s[%d] = ", stem, unit, i, stem, unit, i);
      nm_text_float(t, hi[i]);
      nm_text_put(t, ", got ");
      nm_text_float(t, lo[i]);
      return 0;
    }
  return 1;
}

/* A scalar bound parameter through _vector: finite, then repeated over the motors. */
static int bound_scalar(nm_text *t, const char *parameter, const char *field, double value, double *out, int size) {
  if (!isfinite(value)) {
    nm_config_at(t, parameter);
    nm_text_printf(t, "%s: expected finite values, got ", field);
    nm_text_float(t, value);
    return 0;
  }
  fill(out, size, value);
  return 1;
}

/* weight_presets.preset(name): NULL for "paper" (the defaults); *ok 0 with the message if unknown. */
static const nm_preset *find_preset(nm_text *t, const char *name, int *ok) {
  *ok = 1;
  if (strcmp(name, "paper") == 0) return NULL;
  for (int i = 0; i < nm_preset_count; ++i)
    if (strcmp(name, nm_presets[i].name) == 0) return &nm_presets[i];
  *ok = 0;
  nm_config_at(t, "weights");
  nm_text_put(t, "weights: expected one of [");
  nm_text_str(t, "paper");
  for (int i = 0; i < nm_preset_count; ++i) {
    nm_text_put(t, ", ");
    nm_text_str(t, nm_presets[i].name);
  }
  nm_text_put(t, "], got ");
  nm_text_str(t, name);
  return NULL;
}

/* MpcConfig.braking_gains_s: max(f v / -a, dt / 2) keeps the first argument unless dt / 2 is larger. */
static void braking_gains(nm_config *cfg) {
  double f = cfg->viability_factor, half_dt = 0.5 * cfg->dt;
  for (int i = 0; i < NM; ++i) {
    double up = f * cfg->v_max[i] / -cfg->a_min[i];
    double low = f * -cfg->v_min[i] / cfg->a_max[i];
    cfg->c_up[i] = half_dt > up ? half_dt : up;
    cfg->c_low[i] = half_dt > low ? half_dt : low;
  }
}

/* config_from_parameters, supervisor_from_parameters, the solver the native FMU has, and
 * configured_posture_table, in the order TendonMpc.exit_initialization_mode meets them. */
int nm_config_from_values(const nm_values *values, nm_config *cfg, char *err, size_t err_len) {
  memset(cfg, 0, sizeof *cfg);
  nm_text text, *t = &text;
  nm_text_init(t, err, err_len);
  nm_config_reader r = {values, t, 1};
  nm_params *p = &cfg->params;
  if (!nm_params_read(&r, p)) return 0;   /* config_from_parameters: every value, each entry finite */
  memcpy(cfg->theta_max, p->theta_max_rad, sizeof cfg->theta_max);
  nm_path_spec spec = {p->path_shape, p->path_file, p->path_radius_m, p->path_z_m, p->path_alpha_f_rad,
                       {p->path_ellipse_centre_m[0], p->path_ellipse_centre_m[1], p->path_ellipse_centre_m[2]},
                       {p->path_ellipse_axes_m[0], p->path_ellipse_axes_m[1]}, p->path_ellipse_heading_rad,
                       p->path_ellipse_tilt_rad, p->path_corner_radius_m};

  /* MpcConfig._apply_preset */
  int ok;
  const nm_preset *preset = find_preset(t, p->weights, &ok);
  if (!ok) return 0;
  static const double none[6] = {0};
  weight wp = weight_from(p->w_p, NM_W_P_DEFAULT, preset ? preset->w_p_n : 0, preset ? preset->w_p : none);
  weight ws = weight_from(p->w_s, NM_W_S_DEFAULT, preset ? preset->w_s_n : 0, preset ? &preset->w_s : none);
  weight wt = weight_from(p->w_t, NM_W_T_DEFAULT, preset ? preset->w_t_n : 0, preset ? preset->w_t : none);
  weight wa = weight_from(p->w_a, NM_W_A_DEFAULT, preset ? preset->w_a_n : 0, preset ? preset->w_a : none);
  weight wsig = weight_from(p->w_sigma, NM_W_SIGMA_DEFAULT, preset ? preset->w_sigma_n : 0,
                            preset ? preset->w_sigma : none);
  weight wpost = weight_from(p->posture_weight, NM_POSTURE_WEIGHT_DEFAULT, preset ? preset->posture_weight_n : 0,
                             preset ? &preset->posture_weight : none);

  /* check_fields: each field's own check, on the FMU's values (a preset's weights are checked at
   * build, native_presets.py); then _check_step: dt_s is not a parameter, its default STEP_S. */
  if (!nm_params_check_mpc(t, p)) return 0;
  cfg->horizon = p->horizon;
  cfg->dt = NM_STEP_S;
  cfg->path_period_s = p->path_period_s;
  cfg->s_ref = p->s_ref;
  cfg->measurement_delay_steps = p->measurement_delay_steps;
  cfg->solve_time_budget_s = p->solve_time_budget_s;   /* 0: no budget (None) */

  /* _check_bounds: every lower bound mirrored; then min <= 0 <= max and min < 0 < max hold. */
  const char *theta_params[NM] = {"theta_max_R", "theta_max_e1", "theta_max_e2", "theta_max_W", "theta_max_j1"};
  if (!bound_pair(t, "theta", "_rad", theta_params, NULL, cfg->theta_max, cfg->theta_min, NM)
      || !bound_scalar(t, "theta_dot_max", "theta_dot_max_rad_s", p->theta_dot_max_rad_s, cfg->v_max, NM)
      || !bound_pair(t, "theta_dot", "_rad_s", NULL, "theta_dot_max", cfg->v_max, cfg->v_min, NM)
      || !bound_scalar(t, "theta_ddot_max", "theta_ddot_max_rad_s2", p->theta_ddot_max_rad_s2, cfg->a_max, NM)
      || !bound_pair(t, "theta_ddot", "_rad_s2", NULL, "theta_ddot_max", cfg->a_max, cfg->a_min, NM)
      || !bound_scalar(t, "tau_max", "tau_max_mnm", p->tau_max_mnm, cfg->tau_max, NT)
      || !bound_pair(t, "tau", "_mnm", NULL, "tau_max", cfg->tau_max, cfg->tau_min, NT))
    return 0;

  /* _check_weights (w_s and posture_weight: their field checks, above) */
  if (!weight_vector(t, "w_p", &wp, 3, cfg->w_p) || !weight_vector(t, "w_t", &wt, NT, cfg->w_t)
      || !weight_vector(t, "w_a", &wa, NM, cfg->w_a) || !weight_vector(t, "w_sigma", &wsig, NT, cfg->w_sigma))
    return 0;
  cfg->w_s = ws.x[0];
  cfg->posture_weight = wpost.x[0];
  double w_sigma_min = cfg->w_sigma[0];
  for (int i = 1; i < NT; ++i) w_sigma_min = cfg->w_sigma[i] < w_sigma_min ? cfg->w_sigma[i] : w_sigma_min;
  if (w_sigma_min <= 0.0) {
    nm_config_at(t, "w_sigma");
    nm_text_put(t, "w_sigma: expected weights > 0 (the slacks must cost), got ");
    nm_text_floats(t, cfg->w_sigma, NT, "[", "]");
    return 0;
  }

  /* _check_path (the MpcConfig fields the FMU does not set keep their defaults) */
  if (!nm_config_path_build(&spec, &cfg->path, t)) return 0;
  cfg->feasibility_tol = NM_FEASIBILITY_TOL_DEFAULT;
  cfg->fallback_tol_rad = NM_FALLBACK_TOL_RAD_DEFAULT;
  cfg->viability_factor = NM_VIABILITY_FACTOR_DEFAULT;
  cfg->velocity_anchor_plan = strcmp(p->velocity_anchor, "plan") == 0;
  cfg->rti_iterations = NM_RTI_ITERATIONS_DEFAULT;
  cfg->qp_max_iter = NM_QP_MAX_ITER_DEFAULT;
  braking_gains(cfg);

  if (!nm_config_supervisor(t, p, &cfg->supervisor) || !nm_config_native_solver(t, p->backend, p->solver_mode, cfg))
    goto fail;

  /* MpcController: the table is built (every point's reach checked) whatever the weight; held
   * only when the posture weight is on, else zeros((2, NM)). */
  cfg->posture_points = NM_POSTURE_TABLE_POINTS;
  cfg->posture = malloc((size_t)NM_POSTURE_TABLE_POINTS * NM * sizeof(double));
  if (!cfg->posture) {
    nm_text_put(t, "the posture table: out of memory");
    goto fail;
  }
  if (!nm_config_posture(&spec, &cfg->path, NM_POSTURE_TABLE_POINTS, cfg->posture, t)) goto fail;
  if (!(cfg->posture_weight > 0.0)) {
    cfg->posture_points = 2;
    memset(cfg->posture, 0, 2 * NM * sizeof(double));
  }
  return 1;
fail:
  nm_config_free(cfg);
  return 0;
}

void nm_config_free(nm_config *cfg) {
  if (!cfg) return;
  nm_path_free(&cfg->path);
  free(cfg->posture);
  cfg->posture = NULL;
  cfg->posture_points = 0;
}
