/* The reliability suite's faulty solver for the native controller (test builds only,
 * -DNM_FAULT_INJECTION): every k-th solve's answer is corrupted as the mode says, the way
 * tests/reliability/test_reliability_solver_faults.py's FaultyBackend and SlowBackend corrupt
 * the Python controller's. One process-wide schedule: a test drives one controller at a time. */
#include <math.h>
#include <string.h>
#include <time.h>

#include "nm_types.h"
#include "nm_qp_internal.h"

enum { MODE_FAIL = 1, MODE_NAN = 2, MODE_HUGE = 3, MODE_SLOW = 4 };
static int every, mode, calls, injected;
static double delay_s;
static int z_size;

/* Corrupt every k-th solve (k = 0: none) in mode (1 fail, 2 NaN, 3 huge, 4 slow by delay seconds);
 * z: the decision vector's size. Resets the counts. */
void nm_test_inject(int k, int how, double delay, int z) {
  every = k; mode = how; delay_s = delay; z_size = z; calls = 0; injected = 0;
}

int nm_test_calls(void) { return calls; }
int nm_test_injected(void) { return injected; }

void nm_qp_fault_injection(nm_qp_solution *sol) {
  int i;
  calls++;
  if (every <= 0 || calls % every) return;
  injected++;
  if (mode == MODE_FAIL) {  /* the real answer, but the solver says it failed */
    sol->success = 0;
    strcpy(sol->status, "injected");
  } else if (mode == MODE_NAN || mode == MODE_HUGE) {  /* claims success */
    for (i = 0; i < z_size; i++) sol->x[i] = mode == MODE_NAN ? NAN : sol->x[i] * 1e6 + 1e3;
    sol->success = 1;
    strcpy(sol->status, "garbage");
  } else if (mode == MODE_SLOW) {
    struct timespec t = {(time_t)delay_s, (long)((delay_s - (double)(time_t)delay_s) * 1e9)};
    nanosleep(&t, NULL);
  }
}
