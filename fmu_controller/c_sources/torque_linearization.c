/* linearization_function as hand-written C: the six networks' torques and Jacobians at one state
 * (same operations, sums in the same order): the generated code took 15 us per linearization, these
 * loops 8 us (both with the Python side, measured). Each layer's sums come first and its
 * activations after, in a loop of their own that vectorises (act, torque_common.h).
 * Defines prepended: H1, H2, NX, NNET, FN; then torque_common.h. */

/* The loops, inlined into both copies of TORQUE_ENTRY (torque_common.h). */
static inline TORQUE_INLINE void CAT(FN, _loops)(const double* q, double* tau) {
  double* jac = tau + NNET;
  const double* x = q + NNET * NET_W + 1;
  const double tau_max = q[NNET * NET_W];
  double a1[H1], a2[H2], g1[H1], g2[H2], acc, t, dz;
  int i, j, n;
  for (n = 0; n < NNET; ++n) {
    NET_LAYERS(q, n);
    for (j = 0; j < H1; ++j) {
      acc = 0.0;
      for (i = 0; i < NX; ++i) acc += W1[j * NX + i] * x[i];
      a1[j] = acc + b1[j];
    }
    for (j = 0; j < H1; ++j) a1[j] = act(a1[j]);
    for (j = 0; j < H2; ++j) {
      acc = 0.0;
      for (i = 0; i < H1; ++i) acc += W2[j * H1 + i] * a1[i];
      a2[j] = acc + b2[j];
    }
    for (j = 0; j < H2; ++j) a2[j] = act(a2[j]);
    acc = 0.0;
    for (j = 0; j < H2; ++j) acc += w3[j] * a2[j];
    t = tanh(0.5 * (acc + b3));
    tau[n] = tau_max * t;
    dz = 0.5 * tau_max - 0.5 * tau_max * (t * t);  /* d/dz tau_max tanh(z/2) */
    for (j = 0; j < H2; ++j) g2[j] = (dz * w3[j]) * (1.0 - a2[j] * a2[j]);
    for (i = 0; i < H1; ++i) g1[i] = 0.0;
    for (j = 0; j < H2; ++j) for (i = 0; i < H1; ++i) g1[i] += W2[j * H1 + i] * g2[j];
    for (i = 0; i < H1; ++i) g1[i] *= 1.0 - a1[i] * a1[i];
    for (i = 0; i < NX; ++i) jac[n * NX + i] = 0.0;
    for (j = 0; j < H1; ++j) for (i = 0; i < NX; ++i) jac[n * NX + i] += W1[j * NX + i] * g1[j];
  }
}

TORQUE_ENTRY
