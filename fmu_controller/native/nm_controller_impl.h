/* The controller's own state and the functions its four files give each other (nm_controller.c,
 * nm_intake.c, nm_plan_stream.c, nm_fallback.c). Not part of the cross-module interface
 * (nm_types.h): only these files see inside struct nm_controller. Each member says which
 * attribute of fmu_controller/mpc.py's MpcController it holds.
 */
#ifndef NM_CONTROLLER_IMPL_H
#define NM_CONTROLLER_IMPL_H

#include "nm_constants.h"   /* NM_PLAN_STORE .. NM_SIGMA_SCALE: plan_stream, mpc_measurement, mpc_config, mpc_problem */
#include "nm_types.h"

#define NM_RETURN_LEN (2 * NM_ERR_LEN)

typedef struct {                       /* mpc_fallback._Plan; rows k = 1..n (inputs k = 0..n-1) */
  double theta0[NM], v0[NM];
  double a[NM_MAX_N * NM], s[NM_MAX_N], sigma[NM_MAX_N * NT];
  double theta[NM_MAX_N * NM], v[NM_MAX_N * NM], xi[NM_MAX_N];
  int has_tau_lin;                     /* tau_lin is not None */
  double tau_lin[NM_MAX_N * NT];
} nm_plan;

typedef struct {                       /* plan_stream.SentPlan (decel and dt are the controller's) */
  long label;
  double theta[PLAN_POINTS * NM], v[PLAN_POINTS * NM], xi[PLAN_POINTS];
  double anchor[NM];
  long seq;
} nm_sent_plan;

typedef struct {                       /* SentPlan.point's tuple */
  double theta[NM], v[NM], xi, increment[NM];
} nm_point;

typedef struct {                       /* the step's linearization (tau, M_p, M_v), row-major */
  double tau[NT], mp[NT * NM], mv[NT * NM];
} nm_lin;

struct nm_controller {
  const nm_config *cfg;
  const nm_torque_model *model;
  const nm_horizon *h;
  nm_qp *qp;
  nm_supervisor sup;
  nm_bounds bounds;
  double brake_decel;
  int n;
  double c_theta[NM_MAX_N * NM_MAX_N], c_v[NM_MAX_N * NM_MAX_N], c_xi[NM_MAX_N * NM_MAX_N];
  double free_steps[NM_MAX_N];
  double xi_rate;
  double *p, *check_in, *check_out;      /* _p, _check.input and its output */
  double *posture_step;                  /* _posture_step: (G - 1, NM) */
  int z_shift[NM_Z_PER_STAGE * NM_MAX_N], row_shift[NM_ROWS_PER_STAGE * NM_MAX_N];
  /* the state reset() sets */
  double xi, xi_measured;
  int has_plan; nm_plan plan;
  double lam_x[NM_Z_PER_STAGE * NM_MAX_N], lam_a[NM_ROWS_PER_STAGE * NM_MAX_N];
  int has_last_command; nm_command last_command;
  int shifted_fallbacks;
  double inc_theta[NM_MAX_DELAY][NM], inc_v[NM_MAX_DELAY][NM];   /* _increments, a ring */
  int inc_count, inc_head;                                        /* head: the oldest */
  nm_sent_plan sent[NM_PLAN_STORE];      /* _sent, a ring in insertion order */
  long sent_labels[NM_PLAN_STORE];       /* sent[i].label, packed: a search reads 8 cache lines, not 64 */
  int sent_count, sent_head;
  double first_anchor[NM]; double first_xi;   /* set with the first command sent */
  int has_last_label; long last_label;
  int has_robot_stream; long robot_ks, robot_j; nm_sent_plan robot_plan;   /* _robot_stream */
  long plans_sent;
  int has_label_ahead; long label_ahead;
  long lead_js[NM_LEAD_WINDOW]; int lead_count, lead_head;   /* _lead_js, a ring (head: the oldest) */
  int has_lead_clock; long lead_clock;                         /* _lead_clock */
  long lead_from;                                              /* _lead_from */
  int echo_seen;                                               /* _echo_seen */
  int restart_wait;                                            /* _restart_wait */
  /* per-step scratch, made at creation */
  nm_plan scratch_plan;
  double warm_z[NM_Z_PER_STAGE * NM_MAX_N], warm_lx[NM_Z_PER_STAGE * NM_MAX_N];
  double warm_la[NM_ROWS_PER_STAGE * NM_MAX_N];
  char solver_return[NM_RETURN_LEN];
};

/* numpy's minimum/maximum: NaN in either argument gives NaN (C's fmin/fmax drop it). */
static inline double nm_np_min(double a, double b) { return (a != a || b != b) ? a + b : (a < b ? a : b); }
static inline double nm_np_max(double a, double b) { return (a != a || b != b) ? a + b : (a > b ? a : b); }
/* Python's built-in max(a, b): a unless b > a. */
static inline double nm_py_max(double a, double b) { return b > a ? b : a; }
static inline long nm_py_maxl(long a, long b) { return b > a ? b : a; }

/* nm_plan_stream.c */
void nmc_point(const nm_controller *c, const nm_sent_plan *plan, long j, nm_point *out);
const nm_sent_plan *nmc_sent_get(const nm_controller *c, long label);
int nmc_plausible(const nm_controller *c, nm_echo echo, const nm_point *sent, const double v_meas[NM]);
int nmc_lookup(const nm_controller *c, nm_echo echo, nm_point *out);
void nmc_handover(nm_controller *c, const double theta_m[NM], const double v_m[NM], long k, nm_echo echo,
                  const nm_point *sent, double theta_out[NM], double v_out[NM]);
void nmc_robot_target(nm_controller *c, double theta[NM], double v[NM]);
void nmc_read_lead(nm_controller *c, nm_echo echo);
int nmc_ahead(const nm_controller *c, const double theta_m[NM], const double v_m[NM], double theta_out[NM],
              double v_out[NM]);
long nmc_next_label(nm_controller *c, long k);
void nmc_keep_sent(nm_controller *c, long label, const double *stream_theta, const double *stream_v,
                   const double *stream_xi, const double anchor[NM], int braking);
void nmc_stream(const nm_controller *c, const nm_plan *plan, const nm_command *command, int coast,
                double *theta, double *v, double *xi);

/* nm_intake.c */
void nmc_start_state(nm_controller *c, const double theta_m[NM], const double v_m[NM], long k, nm_echo echo,
                     const nm_point *sent, double theta_out[NM], double theta0[NM], double v0[NM], int *projected);
int nmc_observe(nm_controller *c, long k, const double theta_m[NM], const double v_m[NM], int valid,
                const double *tau_meas, nm_echo echo, nm_point *sent);

/* nm_fallback.c */
void nmc_rollout(const nm_controller *c, const double theta0[NM], const double v0[NM], const double *a,
                 const double *s, const double *sigma, nm_plan *out);
void nmc_stop_plan(const nm_controller *c, const double theta0[NM], const double v0[NM], nm_plan *out);
int nmc_fallback(nm_controller *c, const double theta0[NM], const double v0[NM], const double theta_m[NM],
                 nm_plan *out);
void nmc_braking_step(nm_controller *c, double t_start, long k, const double theta[NM], const double v[NM],
                      int status, int command_valid, nm_step_result *out);

/* nm_controller.c */
void nmc_linearize(const nm_controller *c, const double theta[NM], const double v[NM], nm_lin *lin);
void nmc_finish(nm_controller *c, const nm_plan *plan, const nm_command *command, int status, int ok,
                const char *solver_return, int iterations, const nm_lin *lin, double lin_s, double solver_s,
                double t_start, const double anchor_theta[NM], const double anchor_v[NM], long k, int command_valid,
                nm_step_result *out);

#endif
