/* Nominal kinematics of the Micro-IGES (plant_models/kinematics.py) and the posture table along a
 * path (plant_models/paths/reach.py). The robot's numbers come from plant_models/params.py through
 * the generated nm_constants.h (fmu_controller/native_constants.py), so the
 * C and the Python read the same doubles.
 *
 * Where numpy hands work to BLAS/LAPACK (jac @ jac.T, the 3x3 inverse, pinv by SVD, matrix-vector
 * products) the order of its sums is the library's, not ours: the sums here run in index order,
 * and the inverse and the null-space projector are closed forms. Their results agree with numpy's
 * to rounding; the posture table's test measures how far that carries (far below 1e-10 rad). */
#include <math.h>

#include "nm_constants.h"
#include "nm_types.h"

#define NQ 8       /* joints (params.N_JOINTS) */
#define NCHAIN 7   /* chain joints: the two jaws are one */

/* The defaults of kinematics.inverse_kinematics are NM_IK_* (nm_constants.h). */
/* posture_search: the continuation's steps and the numbers of PULL_FRACTIONS and SEED_BENDS (the
 * header holds their values; a test holds the count of starts to Python's). */
#define NM_CONTINUATION_STEPS 8
#define NM_SEED_COUNT 8
#define NM_PULL_COUNT 3
#define NM_PI 3.141592653589793
/* np.linalg.pinv's default rcond: singular values below rcond * the largest are dropped. */
#define PINV_RCOND 1e-15

static const double theta_max[NM] = {NM_KIN_THETA_MAX_0, NM_KIN_THETA_MAX_1, NM_KIN_THETA_MAX_2,
                                     NM_KIN_THETA_MAX_3, NM_KIN_THETA_MAX_4};

enum { AX_X = 0, AX_Y = 1, AX_Z = 2 };
/* kinematics._CHAIN_AXES and _CHAIN_LINKS */
static const int chain_axes[NCHAIN] = {AX_Z, AX_Y, AX_Y, AX_X, AX_X, AX_Y, AX_X};
static const double chain_links[NCHAIN] = {0.0, NM_KIN_ELBOW_LINK_M, NM_KIN_ELBOW_LINK_M, NM_KIN_ELBOW_LINK_M,
                                           NM_KIN_ELBOW_LINK_M, NM_KIN_WRIST_LINK_M, NM_KIN_JAW_LENGTH_M};

/* kinematics.joint_angles: the products of constants are grouped as Python evaluates them, left to right. */
static void joint_angles(const double th[NM], double q[NQ]) {
  double q_j = 2.0 * asin(NM_KIN_KAPPA_J * th[4]);
  q[0] = th[0] / NM_KIN_ROLL_REDUCTION;
  q[1] = 2.0 * asin(NM_KIN_KAPPA_E1 * th[1]);
  q[2] = 2.0 * asin(NM_KIN_ELBOW_COUPLING * NM_KIN_KAPPA_E1 * th[1]);
  q[3] = 2.0 * asin(NM_KIN_KAPPA_E2 * th[2]);
  q[4] = 2.0 * asin(NM_KIN_ELBOW_COUPLING * NM_KIN_KAPPA_E2 * th[2]);
  q[5] = 2.0 * asin(NM_KIN_KAPPA_W * th[3]);
  q[6] = q_j;
  q[7] = q_j;
}

/* kinematics.joint_rates: 2k / cos(q/2), the roll's 1/G plus 0 * q (so a NaN roll stays NaN). */
static void joint_rates(const double th[NM], double r[NQ]) {
  static const double kappas[NQ - 1] = {NM_KIN_KAPPA_E1, NM_KIN_ELBOW_COUPLING * NM_KIN_KAPPA_E1, NM_KIN_KAPPA_E2,
                                        NM_KIN_ELBOW_COUPLING * NM_KIN_KAPPA_E2, NM_KIN_KAPPA_W, NM_KIN_KAPPA_J,
                                        NM_KIN_KAPPA_J};
  double q[NQ];
  int i;
  joint_angles(th, q);
  r[0] = 1.0 / NM_KIN_ROLL_REDUCTION + 0.0 * q[0];
  for (i = 1; i < NQ; ++i) r[i] = 2.0 * kappas[i - 1] / cos(q[i] / 2.0);
}

/* kinematics._rot: the zeros and ones are 0 * cos(angle) (and + 1), so NaN spreads as in numpy. */
static void rot(int axis, double angle, double m[3][3]) {
  double c = cos(angle), s = sin(angle);
  double z = 0.0 * c, o = 0.0 * c + 1.0;
  if (axis == AX_X) {
    m[0][0] = o; m[0][1] = z; m[0][2] = z;
    m[1][0] = z; m[1][1] = c; m[1][2] = -s;
    m[2][0] = z; m[2][1] = s; m[2][2] = c;
  } else if (axis == AX_Y) {
    m[0][0] = c; m[0][1] = z; m[0][2] = s;
    m[1][0] = z; m[1][1] = o; m[1][2] = z;
    m[2][0] = -s; m[2][1] = z; m[2][2] = c;
  } else {
    m[0][0] = c; m[0][1] = -s; m[0][2] = z;
    m[1][0] = s; m[1][1] = c; m[1][2] = z;
    m[2][0] = z; m[2][1] = z; m[2][2] = o;
  }
}

/* kinematics._matmul (out may not alias a or b) */
static void matmul3(const double a[3][3], const double b[3][3], double out[3][3]) {
  int i, j;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) out[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
}

/* kinematics._chain_from_joints: tip, joint origins and joint frames; origins/frames may be NULL. */
static void chain(const double q[NQ], double tip[3], double origins[NCHAIN][3], double frames[NCHAIN][3][3]) {
  double chain_q[NCHAIN], r[3][3] = {{1.0, 0.0, 0.0}, {0.0, 1.0, 0.0}, {0.0, 0.0, 1.0}}, next[3][3], joint[3][3];
  double pos[3] = {0.0, 0.0, 0.0};
  int k, i, j;
  for (k = 0; k < 6; ++k) chain_q[k] = q[k];
  chain_q[6] = (q[6] + q[7]) / 2.0;
  for (k = 0; k < NCHAIN; ++k) {
    rot(chain_axes[k], chain_q[k], joint);
    matmul3((const double(*)[3])r, (const double(*)[3])joint, next);
    for (i = 0; i < 3; ++i)
      for (j = 0; j < 3; ++j) r[i][j] = next[i][j];
    if (origins)
      for (i = 0; i < 3; ++i) origins[k][i] = pos[i];
    if (frames)
      for (i = 0; i < 3; ++i)
        for (j = 0; j < 3; ++j) frames[k][i][j] = r[i][j];
    for (i = 0; i < 3; ++i) pos[i] = pos[i] + r[i][2] * chain_links[k];
  }
  for (i = 0; i < 3; ++i) tip[i] = pos[i];
}

/* kinematics.tip_position */
void nm_tip_position(const double theta[NM], double p[3]) {
  double q[NQ];
  joint_angles(theta, q);
  chain(q, p, NULL, NULL);
}

/* kinematics.tip_jacobian (the analytic one): axis x (tip - origin) times dq/dtheta, per chain joint. */
void nm_tip_jacobian(const double theta[NM], double jac[3 * NM]) {
  static const int chain_motor[NCHAIN] = {0, 1, 1, 2, 2, 3, 4};
  double q[NQ], tip[3], origins[NCHAIN][3], frames[NCHAIN][3][3], rates[NQ], a[3], r[3], cross[3];
  int k, i, m;
  joint_angles(theta, q);
  chain(q, tip, origins, frames);
  joint_rates(theta, rates);
  for (i = 0; i < 3 * NM; ++i) jac[i] = 0.0 * tip[0];
  for (k = 0; k < NCHAIN; ++k) {
    m = chain_motor[k];
    for (i = 0; i < 3; ++i) {
      a[i] = frames[k][i][chain_axes[k]];
      r[i] = tip[i] - origins[k][i];
    }
    cross[0] = a[1] * r[2] - a[2] * r[1];
    cross[1] = a[2] * r[0] - a[0] * r[2];
    cross[2] = a[0] * r[1] - a[1] * r[0];
    /* chain_rate = rates[:6] + [rates[6]]: chain joint k takes joint k's rate (the jaw: j1's). */
    for (i = 0; i < 3; ++i) jac[i * NM + m] = jac[i * NM + m] + cross[i] * rates[k];
  }
}

/* np.clip(x, lo, hi): NaN passes through. */
static double clip(double x, double lo, double hi) {
  if (x < lo) return lo;
  if (x > hi) return hi;
  return x;
}

/* np.linalg.norm of a 3-vector: sqrt(x . x) (numpy's dot is BLAS ddot: the same sum for n = 3 up
 * to its use of fused multiply-adds). */
static double norm3(const double x[3]) {
  return sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
}

/* np.linalg.inv of a 3x3 (LAPACK gesv on the identity): LU with partial pivoting, then the
 * triangular solves per column of the identity. A singular matrix gives inf/NaN, not an error
 * (Python would raise LinAlgError; the damped matrix it is used for is positive definite). */
static void inverse3(const double a_in[3][3], double out[3][3]) {
  double a[3][3], col[3], t;
  int perm[3] = {0, 1, 2}, i, j, k, p;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) a[i][j] = a_in[i][j];
  for (k = 0; k < 3; ++k) {
    p = k;
    for (i = k + 1; i < 3; ++i)
      if (fabs(a[i][k]) > fabs(a[p][k])) p = i;
    if (p != k) {
      for (j = 0; j < 3; ++j) { t = a[k][j]; a[k][j] = a[p][j]; a[p][j] = t; }
      i = perm[k]; perm[k] = perm[p]; perm[p] = i;
    }
    for (i = k + 1; i < 3; ++i) {
      a[i][k] = a[i][k] / a[k][k];
      for (j = k + 1; j < 3; ++j) a[i][j] = a[i][j] - a[i][k] * a[k][j];
    }
  }
  for (j = 0; j < 3; ++j) {
    for (i = 0; i < 3; ++i) col[i] = perm[i] == j ? 1.0 : 0.0;
    for (i = 1; i < 3; ++i)
      for (k = 0; k < i; ++k) col[i] = col[i] - a[i][k] * col[k];
    for (i = 2; i >= 0; --i) {
      for (k = i + 1; k < 3; ++k) col[i] = col[i] - a[i][k] * col[k];
      col[i] = col[i] / a[i][i];
    }
    for (i = 0; i < 3; ++i) out[i][j] = col[i];
  }
}

/* np.eye(5) - np.linalg.pinv(jac) @ jac: the projector onto the null space of jac (3 x NM).
 * pinv(J) J projects onto J's row space; for full row rank it is J^T (J J^T)^-1 J. Here J J^T is
 * factored by Cholesky with diagonal pivoting, L L^T over the rows it keeps, so Q = L^-1 J_kept
 * has orthonormal rows spanning the row space and the projector is Q^T Q. A row whose pivot is
 * below pinv's cutoff ((rcond * sigma_max)^2 on J J^T's scale) is dropped, as pinv drops its
 * singular value: at the straight tool (theta = 0) the z row of J is exactly zero. */
static void null_projector(const double jac[3 * NM], double null[NM][NM]) {
  double g[3][3], l[3][3] = {{0.0}}, qrow[3][NM], dmax = 0.0, t;
  int kept[3] = {0, 1, 2}, rank = 0, i, j, k, m, p;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) {
      g[i][j] = 0.0;
      for (m = 0; m < NM; ++m) g[i][j] += jac[i * NM + m] * jac[j * NM + m];
    }
  for (i = 0; i < 3; ++i)
    if (g[i][i] > dmax) dmax = g[i][i];
  for (k = 0; k < 3; ++k) {
    p = k;
    for (i = k + 1; i < 3; ++i)
      if (g[i][i] > g[p][p]) p = i;
    if (!(g[p][p] > PINV_RCOND * PINV_RCOND * dmax)) break;
    if (p != k) {  /* symmetric swap of rows and columns k, p (and of L's finished columns) */
      for (j = 0; j < 3; ++j) { t = g[k][j]; g[k][j] = g[p][j]; g[p][j] = t; }
      for (j = 0; j < 3; ++j) { t = g[j][k]; g[j][k] = g[j][p]; g[j][p] = t; }
      for (j = 0; j < k; ++j) { t = l[k][j]; l[k][j] = l[p][j]; l[p][j] = t; }
      i = kept[k]; kept[k] = kept[p]; kept[p] = i;
    }
    l[k][k] = sqrt(g[k][k]);
    for (i = k + 1; i < 3; ++i) l[i][k] = g[i][k] / l[k][k];
    for (i = k + 1; i < 3; ++i)
      for (j = k + 1; j < 3; ++j) g[i][j] = g[i][j] - l[i][k] * l[j][k];
    rank = k + 1;
  }
  for (k = 0; k < rank; ++k)
    for (m = 0; m < NM; ++m) {
      t = jac[kept[k] * NM + m];
      for (j = 0; j < k; ++j) t = t - l[k][j] * qrow[j][m];
      qrow[k][m] = t / l[k][k];
    }
  for (i = 0; i < NM; ++i)
    for (j = 0; j < NM; ++j) {
      t = 0.0;
      for (k = 0; k < rank; ++k) t += qrow[k][i] * qrow[k][j];
      null[i][j] = (i == j ? 1.0 : 0.0) - t;
    }
}

/* nm_inverse_kinematics that also counts its steps (the Jacobians it evaluated), so a test can
 * hold the C to Python's iteration count; not part of nm_types.h. */
int nm_inverse_kinematics_counted(const double target[3], const double *guess_in, double theta_out[NM],
                                  double *residual_m, int *steps);

/* kinematics.inverse_kinematics with its defaults. Returns 1 when the target is reached (theta_out
 * set), else 0 (Python raises InverseKinematicsError): theta_out then holds where the search ended
 * and *residual_m the distance Python's error carries (the error before the last step). residual_m
 * may be NULL; on success it gets the final distance. */
int nm_inverse_kinematics(const double target[3], const double *guess_in, double theta_out[NM], double *residual_m) {
  return nm_inverse_kinematics_counted(target, guess_in, theta_out, residual_m, NULL);
}

int nm_inverse_kinematics_counted(const double target[3], const double *guess_in, double theta_out[NM],
                                  double *residual_m, int *steps) {
  double bounds[NM], guess[NM], theta[NM], tip[3], err[3], jac[3 * NM], a[3][3], ainv[3][3], pinv[NM][3];
  double null[NM][NM], pull[NM], dz[NM], task, post;
  int it, i, j, k, m;
  for (m = 0; m < NM; ++m) {
    bounds[m] = NM_IK_BOUND_FRACTION * theta_max[m];
    guess[m] = guess_in ? guess_in[m] : 0.0;
    theta[m] = clip(guess[m], -bounds[m], bounds[m]);
  }
  nm_tip_position(theta, tip);
  for (i = 0; i < 3; ++i) err[i] = target[i] - tip[i];
  for (it = 0; it < NM_IK_MAX_ITER; ++it) {
    nm_tip_position(theta, tip);
    for (i = 0; i < 3; ++i) err[i] = target[i] - tip[i];
    if (norm3(err) < NM_IK_TOL_M) {
      if (steps) *steps = it;
      for (m = 0; m < NM; ++m) theta_out[m] = theta[m];
      if (residual_m) *residual_m = norm3(err);
      return 1;
    }
    nm_tip_jacobian(theta, jac);
    for (i = 0; i < 3; ++i)
      for (m = 0; m < NM; ++m) jac[i * NM + m] = jac[i * NM + m] * theta_max[m];
    /* jac @ jac.T + damping * np.eye(3) (off the diagonal numpy adds 0.0) */
    for (i = 0; i < 3; ++i)
      for (j = 0; j < 3; ++j) {
        a[i][j] = 0.0;
        for (m = 0; m < NM; ++m) a[i][j] += jac[i * NM + m] * jac[j * NM + m];
        a[i][j] = a[i][j] + (i == j ? NM_IK_DAMPING : 0.0);
      }
    inverse3((const double(*)[3])a, ainv);
    for (m = 0; m < NM; ++m)
      for (j = 0; j < 3; ++j) {
        pinv[m][j] = 0.0;
        for (k = 0; k < 3; ++k) pinv[m][j] += jac[k * NM + m] * ainv[k][j];
      }
    null_projector(jac, null);
    for (m = 0; m < NM; ++m) pull[m] = (theta[m] - guess[m]) / theta_max[m];
    /* pinv @ err - (posture_gain * null) @ pull: Python scales the matrix, then multiplies. */
    for (m = 0; m < NM; ++m) {
      task = 0.0;
      for (k = 0; k < 3; ++k) task += pinv[m][k] * err[k];
      post = 0.0;
      for (j = 0; j < NM; ++j) post += (NM_IK_POSTURE_GAIN * null[m][j]) * pull[j];
      dz[m] = task - post;
    }
    for (m = 0; m < NM; ++m) theta[m] = clip(theta[m] + dz[m] * theta_max[m], -bounds[m], bounds[m]);
  }
  if (steps) *steps = NM_IK_MAX_ITER;
  for (m = 0; m < NM; ++m) theta_out[m] = theta[m];
  if (residual_m) *residual_m = norm3(err);
  return 0;
}

/* ---- posture_search.reach_posture: the starts in its order ---------------------------------- */

/* posture_search.turned_roll: theta_r + G (phi + 2 pi k), k nearest reference_r, inside 95 % of the bound. */
static double turned_roll(double theta_r, double phi, double reference_r) {
  double g = NM_KIN_ROLL_REDUCTION, two_pi = 2.0 * NM_PI;
  double k = floor((reference_r - theta_r - g * phi) / (g * two_pi) + 0.5);
  double roll = theta_r + g * (phi + two_pi * k), bound = 0.95 * theta_max[0];
  while (roll > bound) roll = roll - g * two_pi;   /* a turn (126 rad) is less than the bound (266 rad) */
  while (roll < -bound) roll = roll + g * two_pi;
  return roll;
}

/* posture_search._continued: the previous posture carried to the target in NM_CONTINUATION_STEPS
 * straight steps; 0 and the bound on how far from the target the failing step ended. */
static int continued(const double target[3], const double previous[NM], double theta_out[NM], double *closest) {
  double start[3], point[3], guess[NM], residual = 0.0, rest[3];
  int j, i, m;
  nm_tip_position(previous, start);
  for (m = 0; m < NM; ++m) guess[m] = previous[m];
  for (j = 1; j <= NM_CONTINUATION_STEPS; ++j) {
    for (i = 0; i < 3; ++i) point[i] = start[i] + (target[i] - start[i]) * ((double)j / (double)NM_CONTINUATION_STEPS);
    if (!nm_inverse_kinematics(point, guess, theta_out, &residual)) {
      for (i = 0; i < 3; ++i) rest[i] = target[i] - point[i];
      *closest = residual + norm3(rest);
      return 0;
    }
    for (m = 0; m < NM; ++m) guess[m] = theta_out[m];
  }
  return 1;
}

/* posture_search.SEED_BENDS: (e1, e2, W, j1) as fractions of their bounds, roll 0. */
/* posture_search.PULL_FRACTIONS */
static const double pulls[NM_PULL_COUNT] = {NM_KIN_PULL_0, NM_KIN_PULL_1, NM_KIN_PULL_2};
#define SEED_ROW(s) {NM_KIN_SEED_##s##_0, NM_KIN_SEED_##s##_1, NM_KIN_SEED_##s##_2, NM_KIN_SEED_##s##_3}
static const double seed_bends[NM_SEED_COUNT][NM - 1] = {SEED_ROW(0), SEED_ROW(1), SEED_ROW(2), SEED_ROW(3),
                                                         SEED_ROW(4), SEED_ROW(5), SEED_ROW(6), SEED_ROW(7)};

int nm_reach_posture(const double target[3], const double *previous, double theta_out[NM], nm_reach *out) {
  double residual = 0.0, closest, radial[3], seed[NM], found[NM], turned[NM], phi, reference_r;
  int s, m;
  out->starts = 1;
  out->beyond_tool = 0;
  out->closest_m = 0.0;
  out->tool_length_m = NM_TOOL_LENGTH_M;
  out->distance_m = sqrt(target[0] * target[0] + target[1] * target[1] + target[2] * target[2]);
  if (nm_inverse_kinematics(target, previous, theta_out, &residual)) return 1;
  closest = residual;
  out->closest_m = closest;
  if (!(isfinite(target[0]) && isfinite(target[1]) && isfinite(target[2]))) return 0;
  if (hypot(hypot(target[0], target[1]), target[2]) > NM_TOOL_LENGTH_M) {
    out->beyond_tool = 1;
    return 0;
  }
  if (previous) {
    out->starts += 1;
    if (continued(target, previous, theta_out, &residual)) { out->closest_m = 0.0; return 1; }
    if (residual < closest) closest = residual;
    for (s = 0; s < NM_PULL_COUNT; ++s) {
      for (m = 0; m < NM; ++m) seed[m] = (1.0 - pulls[s]) * previous[m];
      out->starts += 1;
      if (nm_inverse_kinematics(target, seed, theta_out, &residual)) { out->closest_m = 0.0; return 1; }
      if (residual < closest) closest = residual;
    }
  }
  phi = atan2(target[1], target[0]);
  radial[0] = hypot(target[0], target[1]);
  radial[1] = 0.0;
  radial[2] = target[2];
  reference_r = previous ? previous[0] : 0.0;
  for (s = 0; s < NM_SEED_COUNT; ++s) {
    seed[0] = 0.0;
    for (m = 1; m < NM; ++m) seed[m] = seed_bends[s][m - 1] * theta_max[m];
    out->starts += 1;
    if (!nm_inverse_kinematics(radial, seed, found, &residual)) {
      if (residual < closest) closest = residual;
      continue;
    }
    for (m = 0; m < NM; ++m) turned[m] = found[m];
    turned[0] = turned_roll(found[0], phi, reference_r);
    if (nm_inverse_kinematics(target, turned, theta_out, &residual)) { out->closest_m = 0.0; return 1; }
    if (residual < closest) closest = residual;
  }
  out->closest_m = closest;
  return 0;
}

/* reach.posture_table: nm_reach_posture of P_d(xi) on np.linspace(0, 1, points), each point's
 * previous posture the previous point's answer (none for the first). Returns -1 when every point
 * is reached, else the index of the first point no start reached (rows before it are filled,
 * *failure says why). */
int nm_posture_table(const nm_path *path, int points, double *table, nm_reach *failure) {
  double target[3], step, xi;
  nm_reach r;
  int i, div = points - 1;
  /* np.linspace: i * (delta / div) + start, the last point set to stop; one point is start. */
  step = div > 0 ? 1.0 / (double)div : 0.0;
  for (i = 0; i < points; ++i) {
    xi = div > 0 ? (double)i * step + 0.0 : 0.0;
    if (div > 0 && i == points - 1) xi = 1.0;
    nm_path_point(path, xi, target);
    if (!nm_reach_posture(target, i > 0 ? table + (i - 1) * NM : NULL, table + i * NM, &r)) {
      if (failure) *failure = r;
      return i;
    }
  }
  return -1;
}
