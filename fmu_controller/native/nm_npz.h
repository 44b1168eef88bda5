/* A reader of .npz archives as numpy.savez writes them (fmu_controller/torque_model.py read_npz):
 * a zip of stored (uncompressed) .npy entries, each a little-endian array with a v1/v2/v3 header.
 * The whole file is read into one buffer; the arrays point into it. */
#ifndef NM_NPZ_H
#define NM_NPZ_H

#include <stddef.h>

#define NM_NPZ_MAX_ENTRIES 32
#define NM_NPY_MAX_DIMS 8

typedef struct {
  char name[64];                /* the entry's name without ".npy" (the np.load key) */
  char descr[24];               /* numpy's dtype string, e.g. "<f8", "<i8", "<U2854" */
  int ndim;
  long shape[NM_NPY_MAX_DIMS];
  size_t count;                 /* product of shape (1 for a 0-d array) */
  size_t itemsize;
  const unsigned char *data;    /* count * itemsize bytes, C order, in the archive's buffer */
} nm_npy;

typedef struct {
  unsigned char *bytes;         /* the file, owned */
  size_t size;
  int count;
  nm_npy arrays[NM_NPZ_MAX_ENTRIES];
} nm_npz;

/* Reads and checks the archive at path; 0 and a message "<label> <path>: expected ..., got ..."
 * on failure (missing file, not a zip, a compressed or encrypted entry, a CRC mismatch, a
 * truncated entry, a .npy header it cannot read). */
int nm_npz_read(const char *path, const char *label, nm_npz *z, char *err, size_t err_len);
const nm_npy *nm_npz_find(const nm_npz *z, const char *name);   /* NULL if absent */
/* Element i of a "<f8" array (the bytes are little-endian whatever the host). */
double nm_npy_f8(const nm_npy *a, size_t i);
/* A 0-d (or one-element) integer or float array's value as a double; 0 if it is neither. */
int nm_npy_scalar(const nm_npy *a, double *out);
/* numpy's repr of the shape: "()", "(6,)", "(6, 10, 10)". */
void nm_npy_shape_text(const nm_npy *a, char *out, size_t len);
void nm_npz_free(nm_npz *z);

#endif
