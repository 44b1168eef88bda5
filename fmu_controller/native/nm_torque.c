/* The learned torque model in the native controller: TorqueModel.load and its checks
 * (fmu_controller/torque_model.py, torque_arrays.py), the weight vector of
 * torque_networks_compiled.weight_vector, and the six networks' linearization and plan evaluation
 * as CompiledTorqueNetworks runs them: the same C (fmu_controller/c_sources, compiled here with
 * its defines; the compiler needs -I fmu_controller/c_sources), so both give the same bits.
 *
 * The hidden sizes are fixed when the FMU is built (NM_TORQUE_H1, NM_TORQUE_H2: the paper's
 * torque_model.DEFAULT_HIDDEN unless the build says otherwise); a model of other sizes is refused. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_npz.h"
#include "nm_types.h"

#ifndef NM_TORQUE_H1
#define NM_TORQUE_H1 10
#endif
#ifndef NM_TORQUE_H2
#define NM_TORQUE_H2 30
#endif
/* Plan points per call of the compiled plan function. Each point's torques depend on that point
 * alone (the loops over points only interleave independent sums), so n points run as chunks of
 * this many, the last padded, give the bits of a function compiled for n: one instance serves
 * every horizon. */
#define NM_TORQUE_CHUNK 10
#define TORQUE_FORMAT_VERSION 1   /* torque_model.FORMAT_VERSION */

/* The defines torque_networks_compiled.c_source prepends; `act` is renamed per instance, since
 * torque_common.h defines it (static) for each function it is compiled with. */
#define H1 NM_TORQUE_H1
#define H2 NM_TORQUE_H2
#define NX (2 * NM)
#define NNET NT
#define act nm_torque_act_linearization
#define FN nm_torque_linearization
#include "torque_common.h"
#include "torque_linearization.c"
#undef act
#undef FN
#define act nm_torque_act_plan
#define FN nm_torque_plan_chunk
#define NP NM_TORQUE_CHUNK
#include "torque_common.h"
#include "torque_plan.c"
#undef act
#undef FN

#define NW_BUILT (NNET * NET_W + 1)   /* torque_networks_compiled.weight_count(H1, H2) */
/* Room behind the weights for a call's state: the networks read (weights, state) as one vector,
 * so the model's buffer is their input (no 22 KB copy per call). A model serves one controller
 * (each FMU instance loads its own). */
#define STATE_ROOM (2 * NM * NP > NX ? 2 * NM * NP : NX)

static const char *const array_keys[] = {"w1", "b1", "w2", "b2", "w3", "b3", "input_mean", "input_std"};
#define N_ARRAY_KEYS 8
static const char *const required_keys[] = {"format_version", "tau_max_mnm", "metadata_json", "w1", "b1", "w2",
                                            "b2", "w3", "b3", "input_mean", "input_std"};
#define N_REQUIRED_KEYS 11

static int refuse(char *err, size_t len, const char *path, const char *what) {
  snprintf(err, len, "torque model file %s: %s", path, what);
  return 0;
}

/* read_npz's key check: every missing key named, in _REQUIRED_KEYS order, as Python lists them. */
static int check_keys(const nm_npz *z, const char *path, char *err, size_t len) {
  char missing[400] = "", expected[400] = "";
  size_t used = 0, eused = 0;
  int k, any = 0;
  for (k = 0; k < N_REQUIRED_KEYS; ++k) {
    eused += (size_t)snprintf(expected + eused, sizeof expected - eused, "%s'%s'", k ? ", " : "", required_keys[k]);
    if (!nm_npz_find(z, required_keys[k])) {
      used += (size_t)snprintf(missing + used, sizeof missing - used, "%s'%s'", any ? ", " : "", required_keys[k]);
      any = 1;
    }
  }
  if (any) snprintf(err, len, "torque model file %s: expected keys [%s], missing [%s]", path, expected, missing);
  return !any;
}

/* check_shapes (torque_arrays.py): six 10 -> H1 -> H2 -> 1 networks; the message names the first
 * array that disagrees, in Python's order (w1, w2, then b1, b2, w3, b3, input_mean, input_std). */
static int check_shapes(const nm_npy *a[N_ARRAY_KEYS], const char *path, char *err, size_t len) {
  char got[128], msg[400];
  long h1, h2, want[N_ARRAY_KEYS][3];
  int nd[N_ARRAY_KEYS] = {3, 2, 3, 2, 2, 1, 1, 1}, k, d, ok;
  const nm_npy *w1 = a[0], *w2 = a[2];
  if (w1->ndim != 3 || w1->shape[0] != NNET || w1->shape[2] != NX || w1->shape[1] < 1) {
    nm_npy_shape_text(w1, got, sizeof got);
    snprintf(msg, sizeof msg, "w1: expected shape (%d, H1, %d), got %s", NNET, NX, got);
    return refuse(err, len, path, msg);
  }
  h1 = w1->shape[1];
  if (w2->ndim != 3 || w2->shape[0] != NNET || w2->shape[2] != h1 || w2->shape[1] < 1) {
    nm_npy_shape_text(w2, got, sizeof got);
    snprintf(msg, sizeof msg, "w2: expected shape (%d, H2, %ld), got %s", NNET, h1, got);
    return refuse(err, len, path, msg);
  }
  h2 = w2->shape[1];
  want[1][0] = NNET; want[1][1] = h1;
  want[3][0] = NNET; want[3][1] = h2;
  want[4][0] = NNET; want[4][1] = h2;
  want[5][0] = NNET;
  want[6][0] = NX;
  want[7][0] = NX;
  for (k = 1; k < N_ARRAY_KEYS; ++k) {
    if (k == 2) continue;
    ok = a[k]->ndim == nd[k];
    for (d = 0; ok && d < nd[k]; ++d) ok = a[k]->shape[d] == want[k][d];
    if (!ok) {
      nm_npy_shape_text(a[k], got, sizeof got);
      if (nd[k] == 2)
        snprintf(msg, sizeof msg, "%s: expected shape (%ld, %ld), got %s", array_keys[k], want[k][0], want[k][1], got);
      else
        snprintf(msg, sizeof msg, "%s: expected shape (%ld,), got %s", array_keys[k], want[k][0], got);
      return refuse(err, len, path, msg);
    }
  }
  return 1;
}

/* TorqueModel.load (with read_npz and __post_init__'s checks), then weight_vector of the model:
 * per network the layer 1 with the normalisation folded in (torque_arrays.evaluator_arrays:
 * w1s = w1 / input_std, b = b1 - w1s @ input_mean), its bias, layer 2, its bias, w3, b3; then
 * tau_max. The metadata_json entry must be there and be text; its JSON is not parsed here. */
int nm_torque_load(const char *path, nm_torque_model *model, char *err, size_t err_len) {
  nm_npz z;
  const nm_npy *a[N_ARRAY_KEYS], *version, *tau, *meta;
  char msg[600];
  double v, tau_max, *w, *w1s, acc;
  size_t i;
  int k, n, j, h1, h2;
  memset(model, 0, sizeof *model);
  if (!nm_npz_read(path, "torque model file", &z, err, err_len)) return 0;
  if (!check_keys(&z, path, err, err_len)) goto failed;
  version = nm_npz_find(&z, "format_version");
  if (version->ndim != 0 || !nm_npy_scalar(version, &v) || !isfinite(v) || trunc(v) != TORQUE_FORMAT_VERSION) {
    char got[160], shape[100];
    if (version->ndim == 0 && nm_npy_scalar(version, &v)) {
      snprintf(got, sizeof got, "%.17g", v);
    } else {
      nm_npy_shape_text(version, shape, sizeof shape);
      snprintf(got, sizeof got, "an array of shape %s, dtype %s", shape, version->descr);
    }
    snprintf(msg, sizeof msg, "expected format_version %d, got %s", TORQUE_FORMAT_VERSION, got);
    refuse(err, err_len, path, msg);
    goto failed;
  }
  tau = nm_npz_find(&z, "tau_max_mnm");
  if (!nm_npy_scalar(tau, &tau_max)) {
    snprintf(msg, sizeof msg, "tau_max_mnm: expected one number, got %zu of dtype %s", tau->count, tau->descr);
    refuse(err, err_len, path, msg);
    goto failed;
  }
  meta = nm_npz_find(&z, "metadata_json");
  if (meta->descr[1] != 'U' || meta->ndim != 0) {
    snprintf(msg, sizeof msg, "metadata_json: expected a text, got dtype %s", meta->descr);
    refuse(err, err_len, path, msg);
    goto failed;
  }
  for (k = 0; k < N_ARRAY_KEYS; ++k) {
    a[k] = nm_npz_find(&z, array_keys[k]);
    if (strcmp(a[k]->descr, "<f8") != 0) {
      snprintf(msg, sizeof msg, "%s: expected a float array (little-endian float64), got dtype %s", array_keys[k],
               a[k]->descr);
      refuse(err, err_len, path, msg);
      goto failed;
    }
    for (i = 0; i < a[k]->count; ++i)
      if (!isfinite(nm_npy_f8(a[k], i))) {
        snprintf(msg, sizeof msg, "%s: expected finite values, got NaN or inf", array_keys[k]);
        refuse(err, err_len, path, msg);
        goto failed;
      }
  }
  if (!check_shapes(a, path, err, err_len)) goto failed;
  for (i = 0; i < (size_t)NX; ++i)
    if (!(nm_npy_f8(a[7], i) > 0.0)) {
      size_t used = (size_t)snprintf(msg, sizeof msg, "input_std: expected all entries > 0, got [");
      for (j = 0; j < NX && used < sizeof msg; ++j)
        used += (size_t)snprintf(msg + used, sizeof msg - used, j ? ", %.17g" : "%.17g", nm_npy_f8(a[7], (size_t)j));
      if (used < sizeof msg) snprintf(msg + used, sizeof msg - used, "]");
      refuse(err, err_len, path, msg);
      goto failed;
    }
  if (!(isfinite(tau_max) && tau_max > 0.0)) {
    snprintf(msg, sizeof msg, "tau_max_mnm: expected a finite value > 0, got %.17g", tau_max);
    refuse(err, err_len, path, msg);
    goto failed;
  }
  h1 = (int)a[0]->shape[1];
  h2 = (int)a[2]->shape[1];
  if (h1 != H1 || h2 != H2) {
    snprintf(msg, sizeof msg, "expected a model with hidden layer sizes (H1, H2) = (%d, %d), the sizes this FMU was "
             "built for, got (%d, %d) (parameter model_file names a model trained with other sizes)", H1, H2, h1, h2);
    refuse(err, err_len, path, msg);
    goto failed;
  }
  w = malloc((NW_BUILT + STATE_ROOM) * sizeof *w);
  w1s = malloc((size_t)(H1 * NX) * sizeof *w1s);
  if (!w || !w1s) {
    free(w);
    free(w1s);
    refuse(err, err_len, path, "could not allocate the weight vector");
    goto failed;
  }
  for (n = 0; n < NNET; ++n) {
    double *net = w + n * NET_W;
    for (j = 0; j < H1; ++j)
      for (i = 0; i < (size_t)NX; ++i)
        w1s[j * NX + i] = nm_npy_f8(a[0], (size_t)((n * H1 + j) * NX) + i) / nm_npy_f8(a[7], i);
    for (j = 0; j < H1 * NX; ++j) net[j] = w1s[j];
    /* w1s @ input_mean: numpy's matmul may sum its 10 products in another order (BLAS); the test
     * holds the weight vector to Python's. */
    for (j = 0; j < H1; ++j) {
      acc = 0.0;
      for (i = 0; i < (size_t)NX; ++i) acc += w1s[j * NX + i] * nm_npy_f8(a[6], i);
      net[H1 * NX + j] = nm_npy_f8(a[1], (size_t)(n * H1 + j)) - acc;
    }
    for (j = 0; j < H2 * H1; ++j) net[H1 * NX + H1 + j] = nm_npy_f8(a[2], (size_t)(n * H2 * H1 + j));
    for (j = 0; j < H2; ++j) {
      net[H1 * NX + H1 + H2 * H1 + j] = nm_npy_f8(a[3], (size_t)(n * H2 + j));
      net[H1 * NX + H1 + H2 * H1 + H2 + j] = nm_npy_f8(a[4], (size_t)(n * H2 + j));
    }
    net[NET_W - 1] = nm_npy_f8(a[5], (size_t)n);
  }
  w[NNET * NET_W] = tau_max;
  free(w1s);
  nm_npz_free(&z);
  model->h1 = h1;
  model->h2 = h2;
  model->nw = NW_BUILT;
  model->w = w;
  model->tau_max_mnm = tau_max;
  return 1;
failed:
  nm_npz_free(&z);
  return 0;
}

void nm_torque_free(nm_torque_model *model) {
  free(model->w);
  model->w = NULL;
  model->nw = 0;
}

/* CompiledTorqueNetworks.linearize: torque_linearization.c on (weights, theta, theta_dot); its
 * output (tau, then dtau/dx row by row, 6 x 10) split into M_p and M_v. The state is written
 * behind the weights in the model's buffer (STATE_ROOM), which only this call then reads. */
void nm_torque_linearize(const nm_torque_model *m, const double theta[NM], const double v[NM], double tau[NT],
                         double mp[NT * NM], double mv[NT * NM]) {
  double *q = m->w, out[NNET + NNET * NX];
  const double *arg[1];
  double *res[1];
  int i, n;
  for (i = 0; i < NM; ++i) {
    q[NW_BUILT + i] = theta[i];
    q[NW_BUILT + NM + i] = v[i];
  }
  arg[0] = q;
  res[0] = out;
  nm_torque_linearization(arg, res, NULL, NULL, 0);
  for (n = 0; n < NNET; ++n) {
    tau[n] = out[n];
    for (i = 0; i < NM; ++i) {
      mp[n * NM + i] = out[NNET + n * NX + i];
      mv[n * NM + i] = out[NNET + n * NX + NM + i];
    }
  }
}

/* CompiledTorqueNetworks.evaluate_plan: torque_plan.c, NM_TORQUE_CHUNK points per call (see there). */
void nm_torque_plan(const nm_torque_model *m, int n, const double *theta, const double *v, double *tau) {
  double *q = m->w, out[NP * NNET];  /* the state behind the weights, as nm_torque_linearize */
  const double *arg[1];
  double *res[1];
  int start, k, i, count;
  arg[0] = q;
  res[0] = out;
  for (start = 0; start < n; start += NP) {
    count = n - start < NP ? n - start : NP;
    for (k = 0; k < NP; ++k)
      for (i = 0; i < NM; ++i) {
        q[NW_BUILT + k * NM + i] = k < count ? theta[(start + k) * NM + i] : 0.0;
        q[NW_BUILT + NM * NP + k * NM + i] = k < count ? v[(start + k) * NM + i] : 0.0;
      }
    nm_torque_plan_chunk(arg, res, NULL, NULL, 0);
    for (k = 0; k < count * NNET; ++k) tau[start * NNET + k] = out[k];
  }
}
