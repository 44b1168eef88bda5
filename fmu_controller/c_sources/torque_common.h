/* What both torque-network sources share (fmu_controller/torque_networks_compiled.py prepends it,
 * after the defines H1, H2, NX, NNET and FN, the function's name): the network's weight block, the
 * activation, and casadi's work-size query (one input, one output, no work arrays). */
#include <math.h>
#define NET_W (H1 * NX + H1 + H2 * H1 + H2 + H2 + 1)
/* Network n's layers inside the weight vector q: W1 (H1 x NX, row-major), b1, W2 (H2 x H1), b2,
 * w3 (H2) and b3, one NET_W block per network. */
#define NET_LAYERS(q, n)                        \
  const double* W1 = (q) + (n) * NET_W;          \
  const double* b1 = W1 + H1 * NX;               \
  const double* W2 = b1 + H1;                    \
  const double* b2 = W2 + H2 * H1;               \
  const double* w3 = b2 + H2;                    \
  const double b3 = w3[H2]
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

/* tanh through exp, as the casadi expression and the numpy model (copysign: NaN stays NaN) */
static double act(double x) {
  double t = exp(-2.0 * fabs(x));
  return copysign((1.0 - t) / (1.0 + t), x);
}

int CAT(FN, _work)(long long int* sz_arg, long long int* sz_res, long long int* sz_iw, long long int* sz_w) {
  *sz_arg = 1; *sz_res = 1; *sz_iw = 0; *sz_w = 0;
  return 0;
}
