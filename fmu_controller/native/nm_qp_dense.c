/* The dense, slack-free QP of one step from its pieces (fmu_controller/qp_dense.py), and the
 * nm_qp object around it (fmu_controller/solve_path.py DenseDaqpPath).
 *
 * numpy forms H = R'R and the Kronecker sum with BLAS (dsyrk/dgemm), whose summation order (and
 * use of FMA) is the library's; here R'R comes from R's stage structure (track_hessian) and the
 * Kronecker sum is summed in index order, so H can differ from numpy's in the last bits (measured
 * in tests/native/test_qp.py). R itself is not formed. Every other entry is the same product as
 * numpy's, so it is the same number. */
#include "nm_qp_internal.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

/* mpc_problem.condensing_matrices: C_theta[k-1, j] = (k - j - 0.5) dt^2, C_v = dt, below the diagonal. */
static void condensing(int n, double dt, double *c_theta, double *c_v) {
  int k, j;
  for (k = 1; k <= n; k++)
    for (j = 0; j < n; j++) {
      int below = j < k;
      c_theta[(k - 1) * n + j] = below ? ((double)(k - j) - 0.5) * dt * dt : 0.0;
      c_v[(k - 1) * n + j] = below ? dt : 0.0;
    }
}

/* qp_dense.hard_rows: positions, velocities and the two braking rows on a (s columns zero). */
static void hard_rows(nm_qp *qp, const double c_up[NM], const double c_low[NM]) {
  int n = qp->n, m = qp->m, blk, k, i, j, i2;
  for (blk = 0; blk < 4; blk++)
    for (k = 0; k < n; k++)
      for (i = 0; i < NM; i++) {
        double *row = qp->a_hard + (size_t)(blk * NM * n + NM * k + i) * m;
        for (j = 0; j < n; j++)
          for (i2 = 0; i2 < NM; i2++) {
            double eye = i == i2 ? 1.0 : 0.0, ct = qp->c_theta[k * n + j] * eye, cv = qp->c_v[k * n + j];
            double v;
            if (blk == 0) v = ct;
            else if (blk == 1) v = cv * eye;
            else v = ct + cv * (i == i2 ? (blk == 2 ? c_up[i] : c_low[i]) : 0.0);
            row[NM * j + i2] = v;
          }
      }
}

/* The Kronecker factors of DenseQpAssembler.__init__ (C' C products summed in index order, see the
 * file comment). */
static void kron_factors(nm_qp *qp) {
  int n = qp->n, k, j, l;
  const double *ct = qp->c_theta, *cv = qp->c_v;
  for (k = 0; k < n; k++)
    for (j = 0; j < n; j++) {
      double f[4] = {0.0, 0.0, 0.0, 0.0};
      for (l = 0; l < n; l++) {
        f[0] += ct[l * n + k] * ct[l * n + j];
        f[1] += ct[l * n + k] * cv[l * n + j];
        f[2] += cv[l * n + k] * ct[l * n + j];
        f[3] += cv[l * n + k] * cv[l * n + j];
      }
      double *row = qp->kron_factors + (size_t)(k * n + j) * 5;
      row[0] = f[0]; row[1] = f[1]; row[2] = f[2]; row[3] = f[3];
      row[4] = k == j ? 1.0 : 0.0;
    }
}

/* R'R of the tracking rows, from R's stage structure instead of R itself. Stage k's three rows
 * are C_theta[k, j] Jt_k on the a-columns of input j and -ds_k on the s-columns j <= k (C_xi is 1
 * there), zero elsewhere; C_theta[k, j] is nonzero for j <= k. So with Q_k = Jt_k'Jt_k,
 * u_k = Jt_k'ds_k and q_k = ds_k'ds_k (sums over the three rows):
 *   H[a_j1, a_j2] = sum_{k >= max(j1, j2)} C_theta[k, j1] C_theta[k, j2] Q_k,
 *   H[a_j1, s_j2] = -sum_{k >= max(j1, j2)} C_theta[k, j1] u_k,
 *   H[s_j1, s_j2] = sum_{k >= max(j1, j2)} q_k,
 * about N^3/6 small-block products (5.5k multiply-adds at N = 10) where R'R row by row takes
 * 21k. numpy forms R'R with BLAS; the sums here are grouped otherwise, so H differs from numpy's
 * in the last bits (tests/native/test_qp.py holds it to 1e-14 of max |H|). Upper triangle only. */
static inline NM_ALWAYS_INLINE void track_hessian(nm_qp *qp, const double *jt, const double *ds) {
  const int n = qp->n, m = qp->m, na = qp->na;
  const double *c = qp->c_theta;
  double q[NM_MAX_N][NM * NM], u[NM_MAX_N][NM], qs[NM_MAX_N], block[NM * NM];
  int k, r, i, t, j1, j2;
  for (k = 0; k < n; k++) {
    const double *jk = jt + (size_t)3 * k * NM, *dk = ds + 3 * k;
    for (t = 0; t < NM * NM; t++) q[k][t] = 0.0;
    for (i = 0; i < NM; i++) u[k][i] = 0.0;
    qs[k] = 0.0;
    for (r = 0; r < 3; r++) {
      for (i = 0; i < NM; i++) {
        for (t = 0; t < NM; t++) q[k][i * NM + t] += jk[r * NM + i] * jk[r * NM + t];
        u[k][i] += jk[r * NM + i] * dk[r];
      }
      qs[k] += dk[r] * dk[r];
    }
  }
  for (j1 = 0; j1 < n; j1++) {
    for (j2 = j1; j2 < n; j2++) {
      for (t = 0; t < NM * NM; t++) block[t] = 0.0;
      for (k = j2; k < n; k++) {
        const double w = c[k * n + j1] * c[k * n + j2];
        for (t = 0; t < NM * NM; t++) block[t] += w * q[k][t];
      }
      for (i = 0; i < NM; i++)
        memcpy(qp->hess + (size_t)(NM * j1 + i) * m + NM * j2, block + i * NM, NM * sizeof(double));
    }
    for (j2 = 0; j2 < n; j2++) {
      double acc[NM] = {0.0};
      for (k = j1 > j2 ? j1 : j2; k < n; k++)
        for (i = 0; i < NM; i++) acc[i] += c[k * n + j1] * u[k][i];
      for (i = 0; i < NM; i++) qp->hess[(size_t)(NM * j1 + i) * m + na + j2] = -acc[i];
    }
  }
  for (j1 = 0; j1 < n; j1++)
    for (j2 = j1; j2 < n; j2++) {
      double acc = 0.0;
      for (k = j2; k < n; k++) acc += qs[k];
      qp->hess[(size_t)(na + j1) * m + na + j2] = acc;
    }
}

/* DenseQpAssembler._lay_out_bounds: the bounds of y, the hard rows and the torque rows from
 * theta0, v0, tau0, Mp v0 and the config bounds, each entry the operations of qp_dense's numpy
 * (and mpc_problem's casadi expressions), so the same numbers. */
static void bounds(nm_qp *qp) {
  const nm_parts_layout *L = &qp->h->parts;
  const double *P = qp->parts;
  const double *theta0 = P + L->theta0, *v0 = P + L->v0, *tau0 = P + L->tau0, *mp_v0 = P + L->mp_v0;
  const int n = qp->n, na = qp->na, block = NM * n;
  int k, i;
  for (k = 0; k < n; k++) {
    const double ks = qp->dt * (double)(k + 1);
    for (i = 0; i < NM; i++) {
      const int r = k * NM + i;
      const double th_free = theta0[i] + v0[i] * ks;
      qp->lb_hard[r] = P[L->theta_min + i] - th_free;
      qp->ub_hard[r] = P[L->theta_max + i] - th_free;
      qp->lb_hard[block + r] = P[L->v_min + i] - v0[i];
      qp->ub_hard[block + r] = P[L->v_max + i] - v0[i];
      qp->lb_hard[2 * block + r] = -INFINITY;
      qp->ub_hard[2 * block + r] = qp->ub_hard[r] - P[L->c_up + i] * v0[i];
      qp->lb_hard[3 * block + r] = qp->lb_hard[r] - P[L->c_low + i] * v0[i];
      qp->ub_hard[3 * block + r] = INFINITY;
      qp->lb[r] = P[L->a_min + i];
      qp->ub[r] = P[L->a_max + i];
    }
    for (i = 0; i < NT; i++) {
      const double gamma0 = tau0[i] + mp_v0[i] * ks;
      qp->lo_soft[k * NT + i] = P[L->tau_min + i] - gamma0;
      qp->hi_soft[k * NT + i] = P[L->tau_max + i] - gamma0;
    }
    qp->lb[na + k] = 0.0;
    qp->ub[na + k] = 1.0;
  }
}

/* DenseQpAssembler._lay_out and assemble (H = R'R + sum_i kron(F_i, B_i)); inlined into both
 * copies of nm_qp_assemble below. */
static inline NM_ALWAYS_INLINE void assemble(nm_qp *qp) {
  const nm_parts_layout *L = &qp->h->parts;
  const double *parts = qp->parts, *jt = parts + L->jt, *ds = parts + L->ds, *mp = parts + L->mp, *mv = parts + L->mv;
  const double *blocks = parts + L->blocks, sqrt_w_s = parts[L->sqrt_w_s];
  int n = qp->n, m = qp->m, na = qp->na, k, j, i, t, a, b, f;
  /* D's blocks B[k] = C_theta[k, 0] Mp + C_v[k, 0] Mv, Toeplitz below the diagonal. */
  for (k = 0; k < n; k++)
    for (t = 0; t < NT; t++)
      for (j = 0; j < n; j++)
        for (i = 0; i < NM; i++) {
          double v = 0.0;
          if (k >= j) {
            int d = k - j;
            v = qp->c_theta[d * n] * mp[t * NM + i] + qp->c_v[d * n] * mv[t * NM + i];
          }
          qp->a_soft[(size_t)(NT * k + t) * m + NM * j + i] = v;
        }
  double *H = qp->hess;
  bounds(qp);
  track_hessian(qp, jt, ds);
  for (a = 0; a < m; a++) {
    if (a >= na) H[(size_t)a * m + a] += sqrt_w_s * sqrt_w_s;  /* the speed rows 3n + k, after the others */
    for (b = a + 1; b < m; b++) H[(size_t)b * m + a] = H[(size_t)a * m + b];
  }
  for (k = 0; k < n * n; k++)
    for (t = 0; t < NM * NM; t++) {
      double acc = 0.0;
      for (f = 0; f < 5; f++) acc += qp->kron_factors[k * 5 + f] * blocks[f * NM * NM + t];
      qp->kron[(size_t)k * NM * NM + t] = acc;
    }
  for (k = 0; k < n; k++)
    for (i = 0; i < NM; i++)
      for (j = 0; j < n; j++)
        for (t = 0; t < NM; t++)
          qp->hess[(size_t)(NM * k + i) * m + NM * j + t] += qp->kron[(size_t)(k * n + j) * NM * NM + NM * i + t];
}

#ifdef NM_AVX2
static NM_AVX2 void assemble_avx2(nm_qp *qp) { assemble(qp); }
#endif

void nm_qp_assemble(nm_qp *qp) {
#ifdef NM_AVX2
  if (__builtin_cpu_supports("avx2")) {
    assemble_avx2(qp);
    return;
  }
#endif
  assemble(qp);
}

void nm_qp_free(nm_qp *qp) {
  if (!qp) return;
  double *bufs[] = {qp->c_theta, qp->c_v, qp->kron_factors, qp->a_hard, qp->parts, qp->a_soft, qp->hess, qp->lb,
                    qp->ub, qp->lb_hard, qp->ub_hard, qp->lo_soft, qp->hi_soft,
                    qp->kron, qp->w_soft, qp->screen_lb, qp->screen_ub, qp->range_lo, qp->range_hi, qp->a_kept,
                    qp->bu, qp->bl, qp->h_s, qp->g_s, qp->t_s, qp->w_row, qp->y, qp->lam, qp->d, qp->above, qp->below,
                    qp->sol_buf.x, qp->sol_buf.lam_x, qp->sol_buf.lam_a};
  size_t i;
  for (i = 0; i < sizeof bufs / sizeof bufs[0]; i++) free(bufs[i]);
  free(qp->kept); free(qp->sense); free(qp->side); free(qp->new_side); free(qp->seen);
  nm_daqp_arena_free(&qp->arena);
  free(qp);
}

/* DenseDaqpPath.__init__ (DaqpQp(n, max_iter), DenseQpAssembler(n, dt, c_up, c_low)); NULL if
 * out of memory or h is NULL. */
nm_qp *nm_qp_create(const nm_horizon *h, double dt, const double c_up[NM], const double c_low[NM], int max_iter) {
  if (!h) return NULL;
  nm_qp *qp = calloc(1, sizeof *qp);
  if (!qp) return NULL;
  int n = h->n, m = 6 * n, nh = 4 * NM * n, ns = NT * n;
  size_t mm = (size_t)m * m, nn = (size_t)n * n;
  qp->h = h; qp->n = n; qp->m = m; qp->na = NM * n; qp->ns = ns; qp->nh = nh; qp->rows = h->rows;
  qp->z_size = h->z_size; qp->max_iter = max_iter; qp->dt = dt;
#define NM_ALLOC(p, count) ((p) = calloc((count) > 0 ? (size_t)(count) : 1, sizeof *(p)))
  int ok = NM_ALLOC(qp->c_theta, nn) && NM_ALLOC(qp->c_v, nn) && NM_ALLOC(qp->kron_factors, nn * 5) &&
           NM_ALLOC(qp->a_hard, (size_t)nh * m) && NM_ALLOC(qp->parts, h->parts.size) &&
           NM_ALLOC(qp->a_soft, (size_t)ns * m) && NM_ALLOC(qp->hess, mm) &&
           NM_ALLOC(qp->kron, nn * NM * NM) && NM_ALLOC(qp->w_soft, ns) && NM_ALLOC(qp->screen_lb, m) &&
           NM_ALLOC(qp->screen_ub, m) && NM_ALLOC(qp->range_lo, nh) && NM_ALLOC(qp->range_hi, nh) &&
           NM_ALLOC(qp->kept, nh + ns) && NM_ALLOC(qp->lb, m) && NM_ALLOC(qp->ub, m) &&
           NM_ALLOC(qp->lb_hard, nh) && NM_ALLOC(qp->ub_hard, nh) && NM_ALLOC(qp->lo_soft, ns) &&
           NM_ALLOC(qp->hi_soft, ns) && NM_ALLOC(qp->a_kept, (size_t)nh * m) && NM_ALLOC(qp->bu, m + nh) &&
           NM_ALLOC(qp->bl, m + nh) && NM_ALLOC(qp->sense, m + nh) && NM_ALLOC(qp->h_s, mm) &&
           NM_ALLOC(qp->g_s, m) && NM_ALLOC(qp->t_s, ns) && NM_ALLOC(qp->w_row, m) && NM_ALLOC(qp->y, m) && NM_ALLOC(qp->lam, m + nh) &&
           NM_ALLOC(qp->d, ns) && NM_ALLOC(qp->above, ns) && NM_ALLOC(qp->below, ns) && NM_ALLOC(qp->side, ns) &&
           NM_ALLOC(qp->new_side, ns) && NM_ALLOC(qp->seen, (size_t)NM_QP_SOFT_ITERATIONS * ns) &&
           NM_ALLOC(qp->sol_buf.x, h->z_size) && NM_ALLOC(qp->sol_buf.lam_x, h->z_size) &&
           NM_ALLOC(qp->sol_buf.lam_a, h->rows);
#undef NM_ALLOC
  if (!ok) { nm_qp_free(qp); return NULL; }
  condensing(n, dt, qp->c_theta, qp->c_v);
  kron_factors(qp);
  hard_rows(qp, c_up, c_low);
  const nm_parts_layout *L = &h->parts;
  qp->g = qp->parts + L->g;
  return qp;
}

/* DenseDaqpPath.solve without the qpOASES rescue: a failed DAQP answer stays a failure. */
void nm_qp_solve(nm_qp *qp, const double *p, const double *lam_x0, const double *lam_a0, nm_qp_solution *sol,
                 double *data_s, double *solve_s) {
  int k, t;
  sol->x = qp->sol_buf.x; sol->lam_x = qp->sol_buf.lam_x; sol->lam_a = qp->sol_buf.lam_a;
  double t_data = nm_now_s();
  int rc = qp->h->qp_parts(p, qp->parts);
  /* w_soft = np.tile(w_sigma, n): the config's weights, read from this step's pieces. */
  for (k = 0; k < qp->n; k++)
    for (t = 0; t < NT; t++) qp->w_soft[k * NT + t] = qp->parts[qp->h->parts.w_sigma + t];
  nm_qp_assemble(qp);
  double t_sol = nm_now_s();
  (void)rc;  /* casadi's generated code has no failing path: it always returns 0 */
  nm_qp_solve_dense(qp, lam_x0, lam_a0, sol);
#ifdef NM_FAULT_INJECTION
  nm_qp_fault_injection(sol);  /* test builds only: a solver that fails or lies (tests/native) */
#endif
  if (!sol->success) {
    size_t len = strlen(sol->status);
    const char *tail = "; no qpOASES in the native controller";
    if (len + strlen(tail) < sizeof sol->status) memcpy(sol->status + len, tail, strlen(tail) + 1);
  }
  *data_s = t_sol - t_data;
  *solve_s = nm_now_s() - t_sol;
}
