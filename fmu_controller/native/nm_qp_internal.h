/* The QP module's own state, shared by nm_qp_dense.c (assembly, fmu_controller/qp_dense.py) and
 * nm_qp_daqp.c (the slack loop and DAQP, fmu_controller/qp_daqp.py). Not for other modules:
 * they see nm_qp through nm_types.h only. */
#ifndef NM_QP_INTERNAL_H
#define NM_QP_INTERNAL_H

#include "nm_constants.h"   /* NM_SIGMA_SCALE: mpc_problem.SIGMA_SCALE */
#include "nm_daqp_arena.h"
#include "nm_types.h"

#define NM_QP_SOFT_ITERATIONS 12    /* DaqpQp(soft_iterations=12) */
#define NM_QP_PRIMAL_TOL 1e-9       /* DaqpQp(primal_tol=1e-9) */

struct nm_qp {
  const nm_horizon *h;
  int n, m, na, ns, nh, rows, z_size;
  int max_iter;
  double dt;
  /* constant per controller (DenseQpAssembler.__init__) */
  double *c_theta, *c_v;         /* condensing_matrices(n, dt), n x n */
  double *kron_factors;          /* (n*n, 5): C_theta'C_theta, C_theta'C_v, C_v'C_theta, C_v'C_v, I */
  double *a_hard;                /* hard_rows(n, dt, c_up, c_low): nh x m */
  /* per step (the assembler's buffers) */
  double *parts;                 /* h->qp_parts output */
  double *a_soft;                /* ns x m */
  double *hess;                  /* m x m */
  double *kron;                  /* n*n x 25 */
  double *w_soft;                /* np.tile(w_sigma, n) */
  /* the gradient, a view into parts; the bounds, laid out from the parts (bounds()) */
  const double *g;
  double *lb, *ub, *lb_hard, *ub_hard, *lo_soft, *hi_soft;  /* m; m; nh; nh; ns; ns */
  /* the screening (DaqpQp._kept_hard_rows), remade when lb or ub change */
  int screened;
  double *screen_lb, *screen_ub, *range_lo, *range_hi;
  /* the solve's buffers */
  int *kept; int n_kept;         /* nh + ns: the tail holds the rows of S during a guess */
  double *a_kept, *bu, *bl;      /* nh x m; m + nh; m + nh */
  int *sense;                    /* m + nh */
  double *h_s, *g_s, *t_s, *w_row, *y, *lam, *d, *above, *below;
  signed char *side, *new_side, *seen;   /* ns; ns; SOFT_ITERATIONS x ns */
  nm_daqp_arena arena;           /* DAQP's workspace, call after call */
  nm_qp_solution sol_buf;
};

/* DenseQpAssembler.assemble: R, D, H from qp->parts (nm_qp_dense.c). */
void nm_qp_assemble(nm_qp *qp);
/* DaqpQp._kept_hard_rows into qp->kept, qp->n_kept (nm_qp_daqp.c). */
void nm_qp_kept_hard_rows(nm_qp *qp);
/* DaqpQp.solve_dense on the assembled QP (nm_qp_daqp.c). */
void nm_qp_solve_dense(nm_qp *qp, const double *lam_x0, const double *lam_a0, nm_qp_solution *sol);
#ifdef NM_FAULT_INJECTION
/* Test builds only (-DNM_FAULT_INJECTION, tests/native/fault_injection.c): may corrupt the answer
 * of a solve, as the reliability suite's faulty backends do; the shipped FMU has no such hook. */
void nm_qp_fault_injection(nm_qp_solution *sol);
#endif

#endif
