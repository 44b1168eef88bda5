/* The configuration from the FMU's parameters: fmu_controller/controller_spec.py
 * config_from_parameters and supervisor_from_parameters, with the checks and derivations of
 * mpc_config.MpcConfig.__post_init__ and supervisor.SupervisorConfig.__post_init__ in their order,
 * every message worded as Python's str(exc). The path is nm_config_path.c's. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_config_internal.h"
#include "nm_types.h"

static const char *const MOTOR_NAMES[NM] = {"R", "e1", "e2", "W", "j1"};
#define STEP_S 0.01                  /* plant_models.params.STEP_S */
#define ECHO_DELAY (-1)
#define MAX_MEASUREMENT_DELAY_STEPS 5
#define POSTURE_TABLE_POINTS 161     /* mpc_build.POSTURE_TABLE_POINTS */
/* MpcConfig's weight defaults: a preset sets the weights still equal to them. */
#define W_P_DEFAULT 1e8
#define W_S_DEFAULT 10.0
#define W_T_DEFAULT 1e2
#define W_A_DEFAULT 1e-2
#define W_SIGMA_DEFAULT 1e6
#define POSTURE_WEIGHT_DEFAULT 1e4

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

static int one_of(const char *s, const char *const *choices, int n) {
  for (int i = 0; i < n; ++i)
    if (strcmp(s, choices[i]) == 0) return 1;
  return 0;
}

/* "expected one of [...], got '<s>'" of _check_solver and weight_presets.preset. */
static int choice(nm_text *t, const char *parameter, const char *field, const char *s, const char *const *choices,
                  int n) {
  if (one_of(s, choices, n)) return 1;
  nm_config_at(t, parameter);
  nm_text_printf(t, "%s: expected one of ", field);
  nm_text_strs(t, choices, n);
  nm_text_put(t, ", got ");
  nm_text_str(t, s);
  return 0;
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

static const char *const QP_BACKENDS[] = {"qpoases", "osqp", "daqp", "qrqp", "proxqp"};
static const char *const SOLVER_MODES[] = {"rti", "nlp"};
static const char *const VELOCITY_ANCHORS[] = {"measured", "plan"};

/* config_from_parameters, supervisor_from_parameters, the solver the native FMU has, and
 * configured_posture_table, in the order TendonMpc.exit_initialization_mode meets them. */
int nm_config_from_values(const nm_values *values, nm_config *cfg, char *err, size_t err_len) {
  memset(cfg, 0, sizeof *cfg);
  nm_text text, *t = &text;
  nm_text_init(t, err, err_len);
  nm_config_reader r = {values, t, 1};
  char name[32];

  double tau_max = nm_config_real(&r, "tau_max"), v_max = nm_config_real(&r, "theta_dot_max");
  double a_max = nm_config_real(&r, "theta_ddot_max");
  for (int i = 0; i < NM; ++i) {
    snprintf(name, sizeof name, "theta_max_%s", MOTOR_NAMES[i]);
    cfg->theta_max[i] = nm_config_real(&r, name);
  }
  cfg->path_period_s = nm_config_real(&r, "T");
  cfg->s_ref = nm_config_real(&r, "s_ref");
  nm_path_spec spec;
  spec.shape = nm_config_string(&r, "path_shape");
  spec.radius = nm_config_real(&r, "path_radius");
  spec.z = nm_config_real(&r, "path_z");
  spec.alpha_f = nm_config_real(&r, "alpha_f");
  spec.centre[0] = nm_config_real(&r, "ellipse_x");
  spec.centre[1] = nm_config_real(&r, "ellipse_y");
  spec.centre[2] = nm_config_real(&r, "ellipse_z");
  spec.axes[0] = nm_config_real(&r, "ellipse_a");
  spec.axes[1] = nm_config_real(&r, "ellipse_b");
  spec.heading = nm_config_real(&r, "ellipse_heading");
  spec.tilt = nm_config_real(&r, "ellipse_tilt");
  spec.file = nm_config_string(&r, "path_file");
  spec.corner_radius = nm_config_real(&r, "corner_radius");
  cfg->horizon = nm_config_int(&r, "N");
  double w_p = nm_config_real(&r, "w_p"), w_s = nm_config_real(&r, "w_s"), w_t = nm_config_real(&r, "w_t");
  double w_a = nm_config_real(&r, "w_a"), w_sigma = nm_config_real(&r, "w_sigma");
  const char *weights = nm_config_string(&r, "weights");
  double posture_weight = nm_config_real(&r, "posture_weight");
  const char *backend = nm_config_string(&r, "qp_backend"), *mode = nm_config_string(&r, "solver_mode");
  double budget = nm_config_real(&r, "solve_time_budget");
  const char *anchor = nm_config_string(&r, "velocity_anchor");
  cfg->measurement_delay_steps = nm_config_int(&r, "measurement_delay");
  if (!r.ok) return 0;

  /* config_from_parameters: a per-motor entry names its own parameter when not finite. */
  for (int i = 0; i < NM; ++i)
    if (!isfinite(cfg->theta_max[i])) {
      nm_text_printf(t, "parameter theta_max_%s: expected a finite number, got ", MOTOR_NAMES[i]);
      nm_text_float(t, cfg->theta_max[i]);
      return 0;
    }
  const char *vector_names[5] = {"ellipse_x", "ellipse_y", "ellipse_z", "ellipse_a", "ellipse_b"};
  const double vector_values[5] = {spec.centre[0], spec.centre[1], spec.centre[2], spec.axes[0], spec.axes[1]};
  for (int i = 0; i < 5; ++i)
    if (!isfinite(vector_values[i])) {
      nm_text_printf(t, "parameter %s: expected a finite number, got ", vector_names[i]);
      nm_text_float(t, vector_values[i]);
      return 0;
    }

  /* MpcConfig._apply_preset */
  int ok;
  const nm_preset *preset = find_preset(t, weights, &ok);
  if (!ok) return 0;
  static const double none[6] = {0};
  weight wp = weight_from(w_p, W_P_DEFAULT, preset ? preset->w_p_n : 0, preset ? preset->w_p : none);
  weight ws = weight_from(w_s, W_S_DEFAULT, preset ? preset->w_s_n : 0, preset ? &preset->w_s : none);
  weight wt = weight_from(w_t, W_T_DEFAULT, preset ? preset->w_t_n : 0, preset ? preset->w_t : none);
  weight wa = weight_from(w_a, W_A_DEFAULT, preset ? preset->w_a_n : 0, preset ? preset->w_a : none);
  weight wsig = weight_from(w_sigma, W_SIGMA_DEFAULT, preset ? preset->w_sigma_n : 0, preset ? preset->w_sigma : none);
  weight wpost = weight_from(posture_weight, POSTURE_WEIGHT_DEFAULT, preset ? preset->posture_weight_n : 0,
                             preset ? &preset->posture_weight : none);

  /* _check_horizon (dt_s is not a parameter: its default, STEP_S) */
  if (cfg->horizon < 1) {
    nm_text_printf(t, "parameter N: horizon: expected an integer >= 1, got %d", cfg->horizon);
    return 0;
  }
  cfg->dt = STEP_S;

  /* _check_bounds: every lower bound mirrored; then min <= 0 <= max and min < 0 < max hold. */
  const char *theta_params[NM] = {"theta_max_R", "theta_max_e1", "theta_max_e2", "theta_max_W", "theta_max_j1"};
  if (!bound_pair(t, "theta", "_rad", theta_params, NULL, cfg->theta_max, cfg->theta_min, NM)
      || !bound_scalar(t, "theta_dot_max", "theta_dot_max_rad_s", v_max, cfg->v_max, NM)
      || !bound_pair(t, "theta_dot", "_rad_s", NULL, "theta_dot_max", cfg->v_max, cfg->v_min, NM)
      || !bound_scalar(t, "theta_ddot_max", "theta_ddot_max_rad_s2", a_max, cfg->a_max, NM)
      || !bound_pair(t, "theta_ddot", "_rad_s2", NULL, "theta_ddot_max", cfg->a_max, cfg->a_min, NM)
      || !bound_scalar(t, "tau_max", "tau_max_mnm", tau_max, cfg->tau_max, NT)
      || !bound_pair(t, "tau", "_mnm", NULL, "tau_max", cfg->tau_max, cfg->tau_min, NT))
    return 0;

  /* _check_weights */
  if (!weight_vector(t, "w_p", &wp, 3, cfg->w_p) || !weight_vector(t, "w_t", &wt, NT, cfg->w_t)
      || !weight_vector(t, "w_a", &wa, NM, cfg->w_a) || !weight_vector(t, "w_sigma", &wsig, NT, cfg->w_sigma))
    return 0;
  const char *scalar_names[2] = {"w_s", "posture_weight"};
  const double scalar_values[2] = {ws.x[0], wpost.x[0]};
  for (int i = 0; i < 2; ++i)
    if (!(isfinite(scalar_values[i]) && scalar_values[i] >= 0.0)) {
      nm_config_at(t, scalar_names[i]);
      nm_text_printf(t, "%s: expected a finite weight >= 0, got ", scalar_names[i]);
      nm_text_float(t, scalar_values[i]);
      return 0;
    }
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
  cfg->feasibility_tol = 1e-6;
  cfg->fallback_tol_rad = 0.05;
  cfg->viability_factor = 1.0;
  if (!nm_config_positive(t, "T", "path_period_s", cfg->path_period_s)) goto fail;
  if (!(0.0 <= cfg->s_ref && cfg->s_ref <= 1.0)) {
    nm_config_at(t, "s_ref");
    nm_text_put(t, "s_ref: expected a number in [0, 1] (eq. 2g), got ");
    nm_text_float(t, cfg->s_ref);
    goto fail;
  }

  /* _check_solver */
  if (!choice(t, "qp_backend", "backend", backend, QP_BACKENDS, 5)
      || !choice(t, "solver_mode", "solver_mode", mode, SOLVER_MODES, 2)
      || !choice(t, "velocity_anchor", "velocity_anchor", anchor, VELOCITY_ANCHORS, 2))
    goto fail;
  cfg->velocity_anchor_plan = strcmp(anchor, "plan") == 0;
  cfg->rti_iterations = 1;
  cfg->qp_max_iter = 1000;

  /* _check_timing: the FMU's 0 is "no budget" (None) */
  if (budget == 0.0) {
    cfg->solve_time_budget_s = 0.0;
  } else if (!(isfinite(budget) && budget > 0.0)) {
    nm_config_at(t, "solve_time_budget");
    nm_text_put(t, "solve_time_budget_s: expected None or a finite number > 0 (seconds), got ");
    nm_text_float(t, budget);
    goto fail;
  } else {
    cfg->solve_time_budget_s = budget;
  }
  if (!(ECHO_DELAY <= cfg->measurement_delay_steps && cfg->measurement_delay_steps <= MAX_MEASUREMENT_DELAY_STEPS)) {
    nm_text_printf(t, "parameter measurement_delay: measurement_delay_steps: expected %d (from the echo) or an "
                      "integer from 0 to %d, got %d", ECHO_DELAY, MAX_MEASUREMENT_DELAY_STEPS,
                   cfg->measurement_delay_steps);
    goto fail;
  }
  braking_gains(cfg);

  if (!nm_config_supervisor(&r, &cfg->supervisor) || !nm_config_native_solver(t, backend, mode, cfg)) goto fail;

  /* MpcController: the table is built (every point's reach checked) whatever the weight; held
   * only when the posture weight is on, else zeros((2, NM)). */
  cfg->posture_points = POSTURE_TABLE_POINTS;
  cfg->posture = malloc((size_t)POSTURE_TABLE_POINTS * NM * sizeof(double));
  if (!cfg->posture) {
    nm_text_put(t, "the posture table: out of memory");
    goto fail;
  }
  if (!nm_config_posture(&spec, &cfg->path, POSTURE_TABLE_POINTS, cfg->posture, t)) goto fail;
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
