/* For tests/native/test_qp.py: the clock nm_controller.c gives the native controller, and views
 * of the QP module's buffers, so its assembly can be compared with the Python one piece by piece. */
#include <time.h>

#include "nm_qp_internal.h"

double nm_now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

double *nm_qp_test_parts(nm_qp *qp) { return qp->parts; }
const double *nm_qp_test_hess(const nm_qp *qp) { return qp->hess; }
const double *nm_qp_test_a_soft(const nm_qp *qp) { return qp->a_soft; }
const double *nm_qp_test_a_hard(const nm_qp *qp) { return qp->a_hard; }
const double *nm_qp_test_kron_factors(const nm_qp *qp) { return qp->kron_factors; }
double *nm_qp_test_lb(nm_qp *qp) { return qp->lb; }
double *nm_qp_test_ub(nm_qp *qp) { return qp->ub; }
double *nm_qp_test_lb_hard(nm_qp *qp) { return qp->lb_hard; }
double *nm_qp_test_ub_hard(nm_qp *qp) { return qp->ub_hard; }
double *nm_qp_test_lo_soft(nm_qp *qp) { return qp->lo_soft; }
double *nm_qp_test_hi_soft(nm_qp *qp) { return qp->hi_soft; }
const int *nm_qp_test_kept(const nm_qp *qp, int *count) { *count = qp->n_kept; return qp->kept; }
