/* The slack-free QP solved by DAQP (fmu_controller/qp_daqp.py DaqpQp.solve_dense), DAQP called
 * as the daqp Python package's daqp.solve calls it: daqp_quadprog with the settings' defaults,
 * primal_tol and iter_limit set, the sense flags as warm start. daqp_quadprog allocates its
 * workspace per call, as daqp.solve does: a kept workspace would take DAQP's update path, whose
 * numbers need not be daqp.solve's. The workspace comes from the QP's arena (nm_daqp_arena.h).
 *
 * The products d_s'(w d_s), d_s'(w t) and a_soft y are numpy's BLAS products in the Python;
 * here they are summed in index order (last-bit differences, see nm_qp_dense.c). */
#include "nm_qp_internal.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "api.h"

#define DAQP_OPTIMAL 1      /* qp_daqp._OPTIMAL */
#define SENSE_ACTIVE 1      /* qp_daqp._ACTIVE */
#define SENSE_UPPER 2       /* qp_daqp._UPPER */

/* qp_daqp._failed: NaN answer, success 0. */
static void failed(nm_qp *qp, nm_qp_solution *sol, const char *status, int iterations) {
  int i;
  for (i = 0; i < qp->z_size; i++) sol->x[i] = sol->lam_x[i] = NAN;
  for (i = 0; i < qp->rows; i++) sol->lam_a[i] = NAN;
  sol->success = 0;
  sol->iterations = iterations;
  snprintf(sol->status, sizeof sol->status, "%s", status);
}

/* qp_daqp._sense: casadi signs (> 0 at an upper bound) to DAQP's working-set flags. */
static void sense_of(const double *lam, int count, int *out) {
  int i;
  for (i = 0; i < count; i++) out[i] = lam[i] > 0.0 ? (SENSE_ACTIVE | SENSE_UPPER) : (lam[i] < 0.0 ? SENSE_ACTIVE : 0);
}

/* DaqpQp._kept_hard_rows: ranges over the box once per controller (remade if lb or ub change),
 * then the rows those ranges do not keep inside this step's bounds. */
void nm_qp_kept_hard_rows(nm_qp *qp) {
  int m = qp->m, nh = qp->nh, r, j;
  if (!qp->screened || memcmp(qp->screen_lb, qp->lb, m * sizeof(double)) != 0 ||
      memcmp(qp->screen_ub, qp->ub, m * sizeof(double)) != 0) {
    for (r = 0; r < nh; r++) {
      const double *row = qp->a_hard + (size_t)r * m;
      double pos_lb = 0.0, neg_ub = 0.0, pos_ub = 0.0, neg_lb = 0.0, mag = 0.0;
      for (j = 0; j < m; j++) {
        double pos = fmax(row[j], 0.0), neg = fmin(row[j], 0.0);
        pos_lb += pos * qp->lb[j]; neg_ub += neg * qp->ub[j];
        pos_ub += pos * qp->ub[j]; neg_lb += neg * qp->lb[j];
        mag += fabs(row[j]) * fmax(fabs(qp->lb[j]), fabs(qp->ub[j]));
      }
      /* Rounding of the row products: a relative margin, so a row at its bound is kept. */
      double slack = 1e-9 * (mag + 1.0);
      qp->range_lo[r] = (pos_lb + neg_ub) - slack;
      qp->range_hi[r] = (pos_ub + neg_lb) + slack;
    }
    memcpy(qp->screen_lb, qp->lb, m * sizeof(double));
    memcpy(qp->screen_ub, qp->ub, m * sizeof(double));
    qp->screened = 1;
  }
  qp->n_kept = 0;
  for (r = 0; r < nh; r++)
    if (qp->range_lo[r] < qp->lb_hard[r] || qp->range_hi[r] > qp->ub_hard[r]) qp->kept[qp->n_kept++] = r;
}

/* DaqpQp._hard_rows: the kept rows and the bounds of box and kept rows (DAQP_INF for a missing one:
 * an IEEE inf turns DAQP's arithmetic into NaN). */
static void hard_rows_for_daqp(nm_qp *qp) {
  int m = qp->m, i;
  nm_qp_kept_hard_rows(qp);
  memcpy(qp->bu, qp->ub, m * sizeof(double));
  memcpy(qp->bl, qp->lb, m * sizeof(double));
  for (i = 0; i < qp->n_kept; i++) {
    int r = qp->kept[i];
    memcpy(qp->a_kept + (size_t)i * m, qp->a_hard + (size_t)r * m, m * sizeof(double));
    qp->bu[m + i] = fmin(qp->ub_hard[r], DAQP_INF);
    qp->bl[m + i] = fmax(qp->lb_hard[r], -DAQP_INF);
  }
}

/* daqp.solve(H, f, A, bupper, blower, sense, primal_tol=, iter_limit=) of the daqp package. */
static int daqp_solve_as_python(nm_qp *qp, double *hess, double *f, int *iterations) {
  int total = qp->m + qp->n_kept;
  DAQPProblem problem = {qp->m, total, total - qp->n_kept, hess, f, qp->n_kept ? qp->a_kept : NULL, qp->bu, qp->bl,
                         qp->sense, NULL, 0, 0};
  DAQPSettings settings;
  settings.primal_tol = NM_QP_PRIMAL_TOL;
  settings.dual_tol = DAQP_DEFAULT_DUAL_TOL;
  settings.zero_tol = DAQP_DEFAULT_ZERO_TOL;
  settings.pivot_tol = DAQP_DEFAULT_PIVOT_TOL;
  settings.progress_tol = DAQP_DEFAULT_PROG_TOL;
  settings.cycle_tol = DAQP_DEFAULT_CYCLE_TOL;
  settings.iter_limit = qp->max_iter;
  settings.fval_bound = DAQP_INF;
  settings.eps_prox = DAQP_DEFAULT_EPS_PROX;
  settings.eta_prox = DAQP_DEFAULT_ETA;
  settings.rho_soft = DAQP_DEFAULT_RHO_SOFT;
  settings.rel_subopt = DAQP_DEFAULT_REL_SUBOPT;
  settings.abs_subopt = DAQP_DEFAULT_ABS_SUBOPT;
  settings.sing_tol = DAQP_DEFAULT_SING_TOL;
  settings.refactor_tol = DAQP_DEFAULT_REFACTOR_TOL;
  settings.time_limit = 0;
  settings.w_soft = DAQP_DEFAULT_W_SOFT;
  settings.eq_reduction = DAQP_EQ_REDUCTION_AUTO;
  settings.presolve = 1;
  DAQPResult res = {qp->y, qp->lam, 0, 0, 0, 0, 0, 0, 0};
  nm_daqp_arena_begin(&qp->arena);
  daqp_quadprog(&res, &problem, &settings);
  nm_daqp_arena_end(&qp->arena);
  *iterations = res.iter;
  return res.exitflag;
}

/* DaqpQp._solution: y clipped to the box, the slacks, casadi-signed multipliers of the full QP. */
static void solution(nm_qp *qp, nm_qp_solution *sol, int n_in_s, int iterations) {
  int m = qp->m, ns = qp->ns, nh = qp->nh, i;
  for (i = 0; i < m; i++) sol->x[i] = fmin(fmax(qp->y[i], qp->lb[i]), qp->ub[i]);
  for (i = 0; i < qp->rows; i++) sol->lam_a[i] = 0.0;
  for (i = 0; i < qp->n_kept; i++) sol->lam_a[qp->kept[i]] = qp->lam[m + i];
  for (i = 0; i < ns; i++) {
    if (n_in_s) {
      double sigma = fmax(0.0, fmax(qp->above[i], qp->below[i]));
      sol->lam_a[nh + i] = qp->side[i] > 0 ? qp->w_soft[i] * sigma : 0.0;
      sol->lam_a[nh + ns + i] = qp->side[i] < 0 ? -qp->w_soft[i] * sigma : 0.0;
      sol->x[m + i] = sigma / NM_SIGMA_SCALE;
    } else {
      sol->x[m + i] = 0.0;
    }
  }
  for (i = 0; i < m; i++) sol->lam_x[i] = qp->lam[i];
  for (i = 0; i < ns; i++) sol->lam_x[m + i] = 0.0;
  sol->success = 1;
  sol->iterations = iterations;
  snprintf(sol->status, sizeof sol->status, "daqp: optimal (%d of %d hard rows, %d torque rows beyond their bounds)",
           qp->n_kept, nh, n_in_s);
}

/* DaqpQp.solve_dense / _solve: the guess loop over the set of violated torque rows. */
void nm_qp_solve_dense(nm_qp *qp, const double *lam_x0, const double *lam_a0, nm_qp_solution *sol) {
  int m = qp->m, ns = qp->ns, nh = qp->nh, i, j, s, guess, n_seen = 0;
  const double tol = NM_QP_PRIMAL_TOL;
  char msg[NM_ERR_LEN];
  /* Non-finite pieces show up in the gradient (every piece enters it); numpy's pairwise sum and
   * this one differ only in whether a finite sum overflows. */
  double gsum = 0.0;
  for (i = 0; i < m; i++) gsum += qp->g[i];
  if (!isfinite(gsum)) { failed(qp, sol, "daqp: non-finite QP data", 0); return; }
  hard_rows_for_daqp(qp);
  sense_of(lam_x0, m, qp->sense);
  for (i = 0; i < qp->n_kept; i++) sense_of(lam_a0 + qp->kept[i], 1, qp->sense + m + i);
  /* soft_duals.any(): NaN counts as nonzero, as in numpy. */
  const double *soft = lam_a0 + nh;
  int any = 0;
  for (i = 0; i < 2 * ns; i++) if (soft[i] != 0.0) { any = 1; break; }
  for (i = 0; i < ns; i++) qp->side[i] = any ? (signed char)((soft[i] > 0.0) - (soft[ns + i] < 0.0)) : 0;
  for (guess = 0; guess < NM_QP_SOFT_ITERATIONS; guess++) {
    for (s = 0; s < n_seen; s++)
      if (memcmp(qp->seen + (size_t)s * ns, qp->side, ns) == 0) {
        failed(qp, sol, "daqp: the set of violated torque rows cycles", 0);
        return;
      }
    memcpy(qp->seen + (size_t)n_seen++ * ns, qp->side, ns);
    int n_in_s = 0;
    for (i = 0; i < ns; i++) n_in_s += qp->side[i] != 0;
    double *hess = qp->hess, *f = (double *)qp->g;
    if (n_in_s) {
      /* h = H + d_s'(w_s d_s), g = g - d_s'(w_s t) over the rows of S in order. */
      int *rows_s = qp->kept + qp->n_kept, q;  /* the free tail of kept holds S's row indices */
      for (s = 0, q = 0; s < ns; s++)
        if (qp->side[s]) {
          rows_s[q++] = s;
          qp->t_s[s] = qp->w_soft[s] * (qp->side[s] > 0 ? qp->hi_soft[s] : qp->lo_soft[s]);
        }
      /* Each entry summed over S in order, the rows of S outermost for the cache. Torque row s
       * (stage s / NT) is zero from column NM (s / NT + 1) on: those products only add zeros. */
      memset(qp->h_s, 0, (size_t)m * m * sizeof(double));
      for (q = 0; q < n_in_s; q++) {
        const double *row = qp->a_soft + (size_t)rows_s[q] * m;
        int width = NM * (rows_s[q] / NT + 1);
        for (j = 0; j < width; j++) qp->w_row[j] = qp->w_soft[rows_s[q]] * row[j];
        for (i = 0; i < width; i++) {
          double *out = qp->h_s + (size_t)i * m, ri = row[i];
          for (j = 0; j < width; j++) out[j] += ri * qp->w_row[j];
        }
      }
      for (i = 0; i < m * m; i++) qp->h_s[i] = qp->hess[i] + qp->h_s[i];
      for (i = 0; i < m; i++) {
        double acc_g = 0.0;
        for (q = 0; q < n_in_s; q++) acc_g += qp->a_soft[(size_t)rows_s[q] * m + i] * qp->t_s[rows_s[q]];
        qp->g_s[i] = qp->g[i] - acc_g;
      }
      hess = qp->h_s; f = qp->g_s;
    }
    int iterations = 0, flag = daqp_solve_as_python(qp, hess, f, &iterations);
    double ysum = 0.0;
    for (i = 0; i < m; i++) ysum += qp->y[i];
    if (flag != DAQP_OPTIMAL || !isfinite(ysum)) {
      snprintf(msg, sizeof msg, "daqp: exit flag %d", flag);
      failed(qp, sol, msg, iterations);
      return;
    }
    double max_above = -INFINITY, max_below = -INFINITY;
    int nan_seen = 0;
    for (s = 0; s < ns; s++) {
      const double *row = qp->a_soft + (size_t)s * m;
      double d = 0.0;
      for (j = 0; j < m; j++) d += row[j] * qp->y[j];
      qp->d[s] = d;
      qp->above[s] = d - qp->hi_soft[s];
      qp->below[s] = qp->lo_soft[s] - d;
      if (isnan(qp->above[s]) || isnan(qp->below[s])) nan_seen = 1;  /* numpy's max propagates NaN */
      max_above = fmax(max_above, qp->above[s]);
      max_below = fmax(max_below, qp->below[s]);
    }
    int same = 1;
    if (!(n_in_s == 0 && !nan_seen && max_above <= tol && max_below <= tol)) {
      /* A row of S within tol of its bound stays, so rounding at the kink cannot flip the guess. */
      for (s = 0; s < ns; s++) {
        signed char side = qp->side[s];
        int keep = (side > 0 && qp->above[s] >= -tol) || (side < 0 && qp->below[s] >= -tol);
        qp->new_side[s] = keep ? side : (signed char)((qp->above[s] > tol) - (qp->below[s] > tol));
        if (qp->new_side[s] != side) same = 0;
      }
    }
    if (same) { solution(qp, sol, n_in_s, iterations); return; }
    memcpy(qp->side, qp->new_side, ns);
    sense_of(qp->lam, m + qp->n_kept, qp->sense);
  }
  snprintf(msg, sizeof msg, "daqp: no consistent set of violated torque rows in %d guesses", NM_QP_SOFT_ITERATIONS);
  failed(qp, sol, msg, 0);
}
