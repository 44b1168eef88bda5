/* The native controller (TendonMpcNative.fmu): shared constants, types and the functions each
 * module gives the others. The Python controller (fmu_controller/mpc.py and the modules it
 * names) is the readable reference; every function here says which Python it follows, and
 * follows it line for line (same operations in the same order), so both give the same numbers.
 *
 * Conventions: arrays are row-major C arrays; a (k, 5) numpy array is double[k * NM]. A function
 * that can fail returns 0 on success and writes a message into (err, err_len) that names the
 * parameter, the value and what was expected, like the Python error it mirrors.
 *
 * Modules (one .c each, in this directory):
 *   nm_safety.c      fmu_controller/safety.py              bounds, viable set V, shield, braking
 *   nm_path.c        plant_models/paths (trig, piecewise)  P_d(xi), dP_d/dxi
 *   nm_path_file.c, nm_path_spline.c   paths/waypoint_file.py, polyline.py, spline.py (the file paths)
 *   nm_kinematics.c  plant_models/kinematics.py, paths/reach.py   tip position, IK, posture table
 *   nm_supervisor.c  fmu_controller/supervisor.py          the safety supervisor
 *   nm_torque.c, nm_npz.c   fmu_controller/torque_model.py, torque_networks_compiled.py, c_sources/
 *                                                          the .npz model and the six networks
 *   nm_qp_dense.c, nm_qp_daqp.c   fmu_controller/qp_dense.py, qp_daqp.py   dense QP, DAQP
 *   nm_controller*.c, nm_plan_stream.c, nm_intake.c, nm_fallback.c
 *                    fmu_controller/mpc.py, plan_stream.py, mpc_measurement.py, mpc_fallback.py
 *   nm_config*.c     fmu_controller/controller_spec.py, mpc_config.py, supervisor.py (config)
 *   nm_fmi_*.c       fmu_controller/tendon_mpc_fmu.py      the FMU's lifecycle and values, both FMI versions
 *   nm_fmi2*.c, nm_fmi3*.c                                 the FMI 2.0 and FMI 3.0 co-simulation layers
 * Generated at build from the Python tables (cosim/packaging/native_fmu.py): nm_generated*.c (the
 * casadi C of the QP pieces and the answer check per shipped horizon, and their layouts;
 * fmu_controller/native_sources.py), nm_presets.c (the weight presets; native_presets.py),
 * nm_constants.h (the constants the C shares with the Python; native_constants.py),
 * nm_config_table.h/.c (the configuration's parameters and their checks; native_config_table.py)
 * and nm_fmi_table.h (the variable tables; cosim/packaging/native_variable_table.py).
 */
#ifndef NM_TYPES_H
#define NM_TYPES_H

#include <stddef.h>

#include "nm_config_table.h"
#include "nm_constants.h"   /* NM (motors), NT (torques), PLAN_POINTS, NM_STALE_WINDOW, ...: the Python's */

#define NM_MAX_N 40     /* largest horizon a controller buffer is sized for (the range tested: 5..40) */
/* Per stage of the horizon: decision variables (mpc_problem.decision_layout(n).size = 12 n) and
 * constraint rows (row_count(n) = 32 n), what the per-horizon buffers are sized by
 * (tests/native/test_core_buffers.py holds them to the Python). */
#define NM_Z_PER_STAGE 12
#define NM_ROWS_PER_STAGE 32
#define NM_ERR_LEN 1024

/* A hot loop's AVX2 copy, called when the machine has it (__builtin_cpu_supports): no -march, so
 * the binary runs on any x86-64. Without FMA, so both copies give the same bits (as the torque
 * networks' copies, fmu_controller/c_sources/torque_common.h). */
#if defined(__GNUC__) && defined(__x86_64__) && !defined(NM_NO_AVX2)  /* NM_NO_AVX2: the tests' build */
#define NM_AVX2 __attribute__((target("avx2")))
#define NM_ALWAYS_INLINE __attribute__((always_inline))
#else
#define NM_ALWAYS_INLINE
#endif

/* ---- bounds and the viable set (nm_safety.c, fmu_controller/safety.py) ------------------------ */

typedef struct {
  double theta_min[NM], theta_max[NM];
  double v_min[NM], v_max[NM];     /* theta_dot_min/max */
  double a_min[NM], a_max[NM];     /* theta_ddot_min/max */
  double c_up[NM], c_low[NM];      /* braking gains, s */
  double v_lo[NM], v_hi[NM];       /* derived by nm_bounds_derive: the viable velocity range */
  double dt;
} nm_bounds;

typedef struct {
  double theta[NM], theta_dot[NM], theta_ddot[NM];
} nm_command;

void nm_bounds_derive(nm_bounds *b);                                   /* MotionBounds.__post_init__ */
/* violation(bounds, theta, theta_dot, theta_ddot): count states of NM each; a may be NULL. */
double nm_violation(const nm_bounds *b, const double *theta, const double *v, const double *a, int count);
void nm_project_state(const nm_bounds *b, const double theta[NM], const double v[NM], double theta_out[NM],
                      double v_out[NM]);
void nm_stop_step(const nm_bounds *b, const double theta[NM], const double v[NM], nm_command *out);
void nm_coast_step(const nm_bounds *b, const double theta[NM], const double v[NM], double theta_out[NM],
                   double v_out[NM]);
/* shield(bounds, command, fallback) -> (out, change); fallback may equal command. */
double nm_shield(const nm_bounds *b, const nm_command *command, const nm_command *fallback, nm_command *out);
double nm_brake_decel(const nm_bounds *b);
void nm_brake_ticks(const double theta[NM], const double v[NM], double decel, double dt, long ticks,
                    double theta_out[NM], double v_out[NM]);
/* viable_stream: count points, in place. */
void nm_viable_stream(const nm_bounds *b, int count, double *theta, double *v);
int nm_all_finite(const double *x, int count);

/* ---- the path (nm_path.c, plant_models/paths) --------------------------------------------------- */

enum { NM_PATH_CIRCLE = 0, NM_PATH_ELLIPSE = 1, NM_PATH_PIECEWISE = 2 };

typedef struct {
  int shape;
  double radius, z, alpha_f;               /* circle (eq. 4); alpha_f also the ellipse's */
  double centre[3], u[3], v[3];            /* ellipse: centre and semi-axis vectors (trig.ellipse_axes) */
  int segments; double *knots, *coef;      /* piecewise cubic (paths/piecewise.py), owned */
} nm_path;

void nm_path_point(const nm_path *path, double xi, double p[3]);                      /* TipPath.point */
/* TipPath.reference: P_d(min(xi, 1)) and dP_d/dxi there (zero from xi >= 1), count points. */
void nm_path_reference(const nm_path *path, int count, const double *xi, double *p, double *dp);
void nm_path_free(nm_path *path);

/* ---- kinematics (nm_kinematics.c, plant_models/kinematics.py, paths/reach.py) ------------------- */

void nm_tip_position(const double theta[NM], double p[3]);
void nm_tip_jacobian(const double theta[NM], double jac[3 * NM]);
/* inverse_kinematics(target, guess (NULL: none)); 0 and residual_m set if not reached. */
int nm_inverse_kinematics(const double target[3], const double *guess, double theta_out[NM], double *residual_m);
/* Why posture_search.reach_posture found no posture: the starts tried, how close the closest came
 * (m), and whether the target is farther from the tool's base than the tool is long (that
 * distance and the tool's length, m). */
typedef struct {
  int starts;
  double closest_m;
  int beyond_tool;
  double distance_m, tool_length_m;
} nm_reach;
/* posture_search.reach_posture(target, previous (NULL: none)): 1 and theta_out, or 0 and *out. */
int nm_reach_posture(const double target[3], const double *previous, double theta_out[NM], nm_reach *out);
/* reach.posture_table(path, points) into table (points * NM); returns -1 if every point was
 * reached, else the index of the first point no start reached (why in *failure, may be NULL). */
int nm_posture_table(const nm_path *path, int points, double *table, nm_reach *failure);

/* ---- the supervisor (nm_supervisor.c, fmu_controller/supervisor.py) ----------------------------- */

enum { NM_FAULT_NONE = 0, NM_FAULT_TRACKING = 1, NM_FAULT_MOTOR_GAP = 2, NM_FAULT_TORQUE = 3,
       NM_FAULT_ECHO_AGE = 4, NM_FAULT_STALE_RATE = 5 };

typedef struct {
  int enabled;
  double tracking_error_m, motor_gap_rad, motion_share, torque_limit_mnm;
  int torque_steps, echo_age_steps;
  double stale_rate;
} nm_supervisor_config;

typedef struct { int present; long ks, j; } nm_echo;   /* present 0: None (no echo) */

typedef struct {                /* supervisor.PlanPoint */
  double theta[NM];
  double xi;
  int has_increment;
  double increment[NM];
} nm_plan_point;

typedef struct {
  nm_supervisor_config config;
  const nm_path *path;
  double dt;
  int fault;
  long fault_step;
  char reason[NM_ERR_LEN];
  nm_echo last_echo;            /* present 0: None */
  long age;
  int torque_run;
  unsigned char stale[NM_STALE_WINDOW]; int stale_count, stale_head;            /* deque(maxlen) */
  double motion_theta[NM_MOTION_WINDOW + 1][NM], motion_inc[NM_MOTION_WINDOW + 1][NM];
  int motion_count, motion_head;                                                /* deque(maxlen) */
} nm_supervisor;

void nm_supervisor_init(nm_supervisor *s, const nm_supervisor_config *config, const nm_path *path, double dt);
void nm_supervisor_reset(nm_supervisor *s);
void nm_supervisor_restart(nm_supervisor *s);
/* Supervisor.observe; theta_meas, tau_meas (NT), point may be NULL; has_plan_age 0: None. */
int nm_supervisor_observe(nm_supervisor *s, long k, const double *theta_meas, const double *tau_meas, nm_echo echo,
                          const nm_plan_point *point, int point_known, int unreachable, int has_plan_age,
                          long plan_age);

/* ---- the torque model (nm_torque.c) -------------------------------------------------------------- */

typedef struct {
  int h1, h2;
  int nw;             /* weight_vector(model) length (torque_networks_compiled.weight_count) */
  double *w;          /* the weight vector, folded layer 1 (torque_networks_compiled.weight_vector) */
  double tau_max_mnm;
} nm_torque_model;

/* TorqueModel.load(path) and weight_vector; 0 with a message naming the file on failure. */
int nm_torque_load(const char *path, nm_torque_model *model, char *err, size_t err_len);
void nm_torque_free(nm_torque_model *model);
/* CompiledTorqueNetworks.linearize: tau (NT), mp and mv (NT x NM, row-major). */
void nm_torque_linearize(const nm_torque_model *m, const double theta[NM], const double v[NM], double tau[NT],
                         double mp[NT * NM], double mv[NT * NM]);
/* CompiledTorqueNetworks.evaluate_plan: n points (n x NM each) -> tau (n x NT). */
void nm_torque_plan(const nm_torque_model *m, int n, const double *theta, const double *v, double *tau);

/* ---- per-horizon generated code and layouts (nm_generated.c, written at build) ------------------ */

typedef struct {      /* mpc_problem.parameter_layout(n): offsets; config = start of CONFIG_PARAMETERS */
  int size, theta0, v0, xi0, a_bar, s_bar, tau0, mp, mv, theta_post, p_d, dp_d, config;
} nm_param_layout;
typedef struct {      /* mpc_problem.qp_parts_layout(n) */
  int size, jt, ds, sqrt_w_s, blocks, mp, mv, g, w_sigma, theta0, v0, tau0, mp_v0;
  int theta_min, theta_max, v_min, v_max, a_min, a_max, tau_min, tau_max, c_up, c_low;
} nm_parts_layout;
typedef struct {      /* answer_check.input_layout(n); bounds = start of BOUND_INPUTS */
  int size, z, theta0, v0, xi0, tau0, mp, mv, bounds;
} nm_check_in_layout;
typedef struct {      /* answer_check.output_layout(n) */
  int size, theta, v, s, xi, tau, worst;
} nm_check_out_layout;

typedef struct {
  int n;
  nm_param_layout p;
  nm_parts_layout parts;
  nm_check_in_layout check_in;
  nm_check_out_layout check_out;
  int z_size;          /* decision_layout(n).size = 12 n */
  int rows;            /* row_count(n) */
  /* The casadi-generated functions (one vector in, one vector out); 0 on success. */
  int (*qp_parts)(const double *p, double *parts);
  int (*answer_check)(const double *in, double *out);
} nm_horizon;

const nm_horizon *nm_horizon_find(int n);          /* NULL if the FMU was not built for n */
extern const int nm_horizon_list[];
extern const int nm_horizon_count;

/* ---- the QP (nm_qp.c: qp_dense.DenseQpAssembler + qp_daqp.DaqpQp, DAQP compiled in) ------------ */

typedef struct nm_qp nm_qp;
typedef struct {
  double *x, *lam_x, *lam_a;   /* z_size, z_size, rows; buffers owned by the nm_qp */
  int success, iterations;
  char status[NM_ERR_LEN];     /* QpSolution.return_status */
} nm_qp_solution;

nm_qp *nm_qp_create(const nm_horizon *h, double dt, const double c_up[NM], const double c_low[NM], int max_iter);
void nm_qp_free(nm_qp *qp);
/* DenseDaqpPath.solve without the qpOASES rescue: parts = h->qp_parts(p), assemble, DaqpQp.solve_dense
 * warm-started from lam_x0 (z_size) and lam_a0 (rows). data_s, solve_s: seconds. */
void nm_qp_solve(nm_qp *qp, const double *p, const double *lam_x0, const double *lam_a0, nm_qp_solution *sol,
                 double *data_s, double *solve_s);

/* ---- the configuration (nm_config.c) ------------------------------------------------------------- */

typedef struct {
  int horizon;
  double dt;
  double theta_min[NM], theta_max[NM], v_min[NM], v_max[NM], a_min[NM], a_max[NM];
  double tau_min[NT], tau_max[NT];
  double w_p[3], w_s, w_t[NT], w_a[NM], w_sigma[NT];
  double posture_weight, s_ref, path_period_s, viability_factor;
  double c_up[NM], c_low[NM];          /* MpcConfig.braking_gains_s() */
  nm_path path;                        /* owned */
  int rti_iterations, qp_max_iter;
  double feasibility_tol, fallback_tol_rad;
  double solve_time_budget_s;          /* <= 0: no budget (None) */
  int measurement_delay_steps;         /* -1: ECHO_DELAY */
  int velocity_anchor_plan;            /* 1: "plan", 0: "measured" */
  nm_supervisor_config supervisor;
  int posture_points;                  /* rows of posture (>= 2) */
  double *posture;                     /* (posture_points, NM), owned: configured_posture_table or zeros((2, 5)) */
  nm_params params;                    /* the FMU's values of the table's fields, checked (nm_config_table.h) */
} nm_config;

/* Parameter values as the FMU layer holds them, looked up by FMU parameter name. */
typedef struct nm_values nm_values;
int nm_values_real(const nm_values *v, const char *name, double *out);     /* 0 if no such Real */
int nm_values_int(const nm_values *v, const char *name, int *out);         /* 0 if no such Integer */
const char *nm_values_string(const nm_values *v, const char *name);       /* NULL if no such String */

/* config_from_parameters + supervisor_from_parameters + configured_posture_table; 0 and a
 * message ("parameter <name>: expected ..., got ...") on the first invalid parameter. */
int nm_config_from_values(const nm_values *values, nm_config *cfg, char *err, size_t err_len);
void nm_config_free(nm_config *cfg);

/* ---- the controller (nm_controller.c) ------------------------------------------------------------ */

enum { NM_OK = 0, NM_STATE_PROJECTED = 1, NM_BOUND_REPAIRED = 2, NM_FALLBACK_SHIFTED = 3, NM_FALLBACK_STOP = 4,
       NM_INPUT_INVALID = 5, NM_SUPERVISED_STOP = 6 };   /* mpc_result.MpcStatus */

typedef struct {
  double theta[NM], theta_dot[NM], tau[NT];   /* measured; tau watched by the supervisor */
  int state_valid;
  long applied_step, applied_point;           /* the echo (used when measurement_delay_steps == -1) */
  long step_index;                            /* k */
} nm_step_input;

typedef struct {                               /* what TendonMpc.do_step writes from an MpcResult */
  int command_valid;
  nm_command command;
  double stream_theta[PLAN_POINTS * NM], stream_theta_dot[PLAN_POINTS * NM];
  double tau_pred[NT];
  double s0, xi, xi_measured, slack_max, lin_err_max;
  double total_s, solver_s, linearization_s;
  int status, iterations;
  long cmd_step;
  int fault, halted;
  const char *fault_reason;                    /* the supervisor's, valid until the next step */
  const char *solver_return;
} nm_step_result;

typedef struct nm_controller nm_controller;
/* MpcController(config, model, supervisor=config->supervisor); NULL and a message on failure
 * (e.g. a horizon this FMU was not built for). Keeps pointers to cfg and model. */
nm_controller *nm_controller_create(const nm_config *cfg, const nm_torque_model *model, char *err, size_t err_len);
/* The same with a horizon the build did not compile in (extra: its table entry, from a library
 * of its generated code the host compiled and loaded; fmu_controller/core_horizons.py). */
nm_controller *nm_controller_create_with(const nm_config *cfg, const nm_torque_model *model, const nm_horizon *extra,
                                         char *err, size_t err_len);
void nm_controller_free(nm_controller *c);
void nm_controller_step(nm_controller *c, const nm_step_input *in, nm_step_result *out);
const nm_bounds *nm_controller_bounds(const nm_controller *c);
double nm_controller_brake_decel(const nm_controller *c);

/* ---- time ---------------------------------------------------------------------------------------- */
double nm_now_s(void);   /* CLOCK_MONOTONIC seconds (nm_controller.c) */

#endif
