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

#include <stdint.h>
#include <string.h>

/* tanh through exp, as the casadi expression and the numpy model: (1 - t) / (1 + t) with
 * t = exp(-2|x|), copysign for the sign (NaN stays NaN). The exp is written out, so a loop of act
 * over plan points vectorises (a call of libm's exp per element does not): y = n ln2 + r with
 * |r| <= ln2 / 2 (ln2 in two parts, n ln2's high part exact), exp(r) by its Taylor series to r^13
 * (remainder below 5e-18), 2^n from n's bits. Measured against glibc's exp on 4e7 points of
 * [-40, 0]: at most 1 ulp apart, tanh at most 2.2e-16. Below -40, t < 2^-57 and the quotient
 * rounds to 1 either way, so y stops there (a NaN compares false and goes through). */
static inline double act(double x) {
  const double shifter = 0x1.8p52; /* adding it rounds to an integer held in the low bits */
  double y = -2.0 * fabs(x), kd, n, r, p, scale, t;
  uint64_t bits;
  y = y < -40.0 ? -40.0 : y;
  kd = y * 0x1.71547652b82fep0 + shifter;
  n = kd - shifter;
  r = (y - n * 0x1.62e42fefa3800p-1) - n * 0x1.ef35793c76730p-45;
  p = 1.0 / 6227020800.0;
  p = p * r + 1.0 / 479001600.0;
  p = p * r + 1.0 / 39916800.0;
  p = p * r + 1.0 / 3628800.0;
  p = p * r + 1.0 / 362880.0;
  p = p * r + 1.0 / 40320.0;
  p = p * r + 1.0 / 5040.0;
  p = p * r + 1.0 / 720.0;
  p = p * r + 1.0 / 120.0;
  p = p * r + 1.0 / 24.0;
  p = p * r + 1.0 / 6.0;
  p = p * r + 0.5;
  p = p * r + 1.0;
  p = p * r + 1.0;
  memcpy(&bits, &kd, sizeof bits);
  bits = (bits + 1023u) << 52; /* n's low bits + the exponent bias, shifted into the exponent */
  memcpy(&scale, &bits, sizeof scale);
  t = p * scale;
  return copysign((1.0 - t) / (1.0 + t), x);
}

/* The networks' loops in an AVX2 copy too, called when the machine has it (torque_plan.c): 4 values
 * per instruction instead of 2. Without FMA (not enabled), so both copies do the same operations
 * and give the same bits. A plain branch, not GCC's target_clones, whose ifunc would export the
 * function from the FMU's binary. */
#if defined(__GNUC__) && defined(__x86_64__) && !defined(TORQUE_NO_AVX2)  /* NO_AVX2: the tests' build */
#define TORQUE_AVX2 __attribute__((target("avx2")))
#define TORQUE_INLINE __attribute__((always_inline))
#else
#define TORQUE_INLINE
#endif

/* The casadi entry point FN of a source whose loops are CAT(FN, _loops)(q, out) (defined before
 * it): the AVX2 copy of the loops where the machine has it, else the plain one. */
#ifdef TORQUE_AVX2
#define TORQUE_ENTRY                                                                          \
  static TORQUE_AVX2 void CAT(FN, _avx2)(const double* q, double* out) { CAT(FN, _loops)(q, out); } \
  int FN(const double** arg, double** res, long long int* iw, double* w, int mem) {          \
    (void)iw; (void)w; (void)mem;                                                             \
    if (__builtin_cpu_supports("avx2")) CAT(FN, _avx2)(arg[0], res[0]);                       \
    else CAT(FN, _loops)(arg[0], res[0]);                                                     \
    return 0;                                                                                 \
  }
#else
#define TORQUE_ENTRY                                                                 \
  int FN(const double** arg, double** res, long long int* iw, double* w, int mem) { \
    (void)iw; (void)w; (void)mem;                                                    \
    CAT(FN, _loops)(arg[0], res[0]);                                                 \
    return 0;                                                                        \
  }
#endif

int CAT(FN, _work)(long long int* sz_arg, long long int* sz_res, long long int* sz_iw, long long int* sz_w) {
  *sz_arg = 1; *sz_res = 1; *sz_iw = 0; *sz_w = 0;
  return 0;
}
