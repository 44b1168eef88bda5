/* plan_torque_function as hand-written C: the six networks at NP plan points. Same operations in the
 * same order as casadi's generated code, but for exp (written out in act, torque_common.h: within
 * 1 ulp of libm's); there every operation is one scalar statement, point after point, here every
 * layer runs over all points in the innermost loop, which the compiler vectorises (78 us -> 29 us
 * for 10 points, measured). Casadi's calling convention, so CompiledVectorFunction loads it like
 * generated code. Defines prepended: H1, H2, NX, NNET, NP, NM, FN; then torque_common.h. */

/* The loops, inlined into both copies of TORQUE_ENTRY (torque_common.h). */
static inline TORQUE_INLINE void CAT(FN, _loops)(const double* q, double* out) {
  const double* theta = q + NNET * NET_W + 1;
  const double* v = theta + NM * NP;
  const double tau_max = q[NNET * NET_W];
  double x[NX][NP], a1[H1][NP], a2[H2][NP], acc[NP];
  int i, j, k, n;
  for (k = 0; k < NP; ++k)
    for (i = 0; i < NM; ++i) { x[i][k] = theta[k * NM + i]; x[NM + i][k] = v[k * NM + i]; }
  for (n = 0; n < NNET; ++n) {
    NET_LAYERS(q, n);
    for (j = 0; j < H1; ++j) {
      for (k = 0; k < NP; ++k) acc[k] = 0.0;
      for (i = 0; i < NX; ++i) { double c = W1[j * NX + i]; for (k = 0; k < NP; ++k) acc[k] += c * x[i][k]; }
      for (k = 0; k < NP; ++k) a1[j][k] = act(acc[k] + b1[j]);
    }
    for (j = 0; j < H2; ++j) {
      for (k = 0; k < NP; ++k) acc[k] = 0.0;
      for (i = 0; i < H1; ++i) { double c = W2[j * H1 + i]; for (k = 0; k < NP; ++k) acc[k] += c * a1[i][k]; }
      for (k = 0; k < NP; ++k) a2[j][k] = act(acc[k] + b2[j]);
    }
    for (k = 0; k < NP; ++k) acc[k] = 0.0;
    for (j = 0; j < H2; ++j) { double c = w3[j]; for (k = 0; k < NP; ++k) acc[k] += c * a2[j][k]; }
    for (k = 0; k < NP; ++k) out[k * NNET + n] = tau_max * tanh(0.5 * (acc[k] + b3));
  }
}

TORQUE_ENTRY
