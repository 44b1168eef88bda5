/* The .npz reader of nm_npz.h: the part of zipfile and numpy.lib.format that np.load uses on an
 * archive written by numpy.savez (stored entries; numpy marks them zip64 in the local headers). */
#include "nm_npz.h"

#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#define SIG_LOCAL 0x04034b50UL
#define SIG_CENTRAL 0x02014b50UL
#define SIG_END 0x06054b50UL

static unsigned long u16(const unsigned char *p) { return (unsigned long)p[0] | ((unsigned long)p[1] << 8); }
static unsigned long u32(const unsigned char *p) { return u16(p) | (u16(p + 2) << 16); }
static uint64_t u64(const unsigned char *p) { return (uint64_t)u32(p) | ((uint64_t)u32(p + 4) << 32); }

/* zlib's CRC-32, bit by bit (the archive is read once, at load) */
static unsigned long crc32_of(const unsigned char *p, size_t n) {
  unsigned long c = 0xFFFFFFFFUL;
  size_t i;
  int k;
  for (i = 0; i < n; ++i) {
    c ^= p[i];
    for (k = 0; k < 8; ++k) c = (c & 1UL) ? (c >> 1) ^ 0xEDB88320UL : c >> 1;
  }
  return (c ^ 0xFFFFFFFFUL) & 0xFFFFFFFFUL;
}

static int fail(char *err, size_t len, const char *label, const char *path, const char *what) {
  snprintf(err, len, "%s %s: %s", label, path, what);
  return 0;
}

/* numpy.lib.format's header: {'descr': '<f8', 'fortran_order': False, 'shape': (6, 10, 10), } */
static int parse_header(const char *h, size_t hlen, nm_npy *a, char *why, size_t why_len) {
  char text[1024];
  const char *p, *q;
  size_t n, k;
  if (hlen >= sizeof text) { snprintf(why, why_len, "a .npy header under %zu bytes, got %zu", sizeof text, hlen); return 0; }
  memcpy(text, h, hlen);
  text[hlen] = '\0';
  p = strstr(text, "'descr':");
  if (!p || !(p = strchr(p + 8, '\'')) || !(q = strchr(p + 1, '\'')) || (size_t)(q - p - 1) >= sizeof a->descr) {
    snprintf(why, why_len, "a .npy header with a simple 'descr', got %s", text);
    return 0;
  }
  memcpy(a->descr, p + 1, (size_t)(q - p - 1));
  a->descr[q - p - 1] = '\0';
  p = strstr(text, "'fortran_order':");
  if (!p) { snprintf(why, why_len, "a .npy header with 'fortran_order', got %s", text); return 0; }
  for (p += 16; *p == ' '; ++p) {}
  if (strncmp(p, "False", 5) != 0) { snprintf(why, why_len, "an array in C order, got %s", text); return 0; }
  p = strstr(text, "'shape':");
  if (!p || !(p = strchr(p, '(')) || !(q = strchr(p, ')'))) {
    snprintf(why, why_len, "a .npy header with a 'shape' tuple, got %s", text);
    return 0;
  }
  a->ndim = 0;
  a->count = 1;
  for (++p; p < q;) {
    char *end;
    long v;
    while (p < q && (*p == ' ' || *p == ',')) ++p;
    if (p >= q) break;
    v = strtol(p, &end, 10);
    if (end == p || v < 0 || a->ndim >= NM_NPY_MAX_DIMS) {
      snprintf(why, why_len, "a shape of at most %d non-negative sizes, got %s", NM_NPY_MAX_DIMS, text);
      return 0;
    }
    a->shape[a->ndim++] = v;
    a->count *= (size_t)v;
    p = end;
  }
  /* little-endian (or byte-order free) numbers, and numpy's fixed-width unicode strings */
  n = strlen(a->descr);
  if (n < 3 || (a->descr[0] != '<' && a->descr[0] != '|')) {
    snprintf(why, why_len, "a little-endian dtype, got %s", a->descr);
    return 0;
  }
  k = (size_t)strtoul(a->descr + 2, NULL, 10);
  a->itemsize = a->descr[1] == 'U' ? 4 * k : k;
  return 1;
}

static int read_file(const char *path, nm_npz *z) {
  FILE *f = fopen(path, "rb");
  long size;
  if (!f) return 0;
  if (fseek(f, 0, SEEK_END) != 0 || (size = ftell(f)) < 0 || fseek(f, 0, SEEK_SET) != 0) { fclose(f); return 0; }
  z->bytes = malloc(size > 0 ? (size_t)size : 1);
  z->size = (size_t)size;
  if (!z->bytes || fread(z->bytes, 1, z->size, f) != z->size) { fclose(f); return 0; }
  fclose(f);
  return 1;
}

int nm_npz_read(const char *path, const char *label, nm_npz *z, char *err, size_t err_len) {
  char why[1200];
  const unsigned char *b, *end = NULL, *c;
  size_t i, entries, cd_off;
  memset(z, 0, sizeof *z);
  struct stat st;
  if (stat(path, &st) != 0 || !S_ISREG(st.st_mode)) /* read_npz: not path.is_file() */
    return fail(err, err_len, label, path, "expected an existing .npz file, got none");
  if (!read_file(path, z)) {
    nm_npz_free(z);
    return fail(err, err_len, label, path, "expected a readable .npz archive, got a file that cannot be read "
                "(truncated, or not this kind of file?)");
  }
  b = z->bytes;
  for (i = z->size >= 22 ? z->size - 22 : 0; z->size >= 22; --i) {  /* the end record, before a comment */
    if (u32(b + i) == SIG_END) { end = b + i; break; }
    if (i == 0 || z->size - i > 22 + 65535) break;
  }
  if (!end) {
    nm_npz_free(z);
    return fail(err, err_len, label, path, "expected a readable .npz archive (a zip file), got no zip end record "
                "(truncated, or not this kind of file?)");
  }
  entries = u16(end + 10);
  cd_off = u32(end + 16);
  if (entries == 0xFFFF || cd_off == 0xFFFFFFFFUL || entries > NM_NPZ_MAX_ENTRIES || cd_off > z->size) {
    snprintf(why, sizeof why, "expected a small .npz archive (at most %d entries, no zip64 directory), got %zu "
             "entries at offset %zu of %zu bytes", NM_NPZ_MAX_ENTRIES, entries, cd_off, z->size);
    nm_npz_free(z);
    return fail(err, err_len, label, path, why);
  }
  c = b + cd_off;
  for (i = 0; i < entries; ++i) {
    nm_npy *a = &z->arrays[i];
    unsigned long method, flags, crc, name_len, extra_len, comment_len;
    uint64_t csize, usize, local;
    const unsigned char *data, *x;
    size_t hlen, hstart, nlen;
    if ((size_t)(c - b) + 46 > z->size || u32(c) != SIG_CENTRAL) {
      nm_npz_free(z);
      return fail(err, err_len, label, path, "expected a readable .npz archive, got a damaged zip directory");
    }
    flags = u16(c + 8); method = u16(c + 10); crc = u32(c + 16);
    csize = u32(c + 20); usize = u32(c + 24); local = u32(c + 42);
    name_len = u16(c + 28); extra_len = u16(c + 30); comment_len = u16(c + 32);
    if ((size_t)(c - b) + 46 + name_len + extra_len + comment_len > z->size) {
      nm_npz_free(z);
      return fail(err, err_len, label, path, "expected a readable .npz archive, got a damaged zip directory");
    }
    for (x = c + 46 + name_len; x + 4 <= c + 46 + name_len + extra_len; x += 4 + u16(x + 2)) {
      const unsigned char *f = x + 4;  /* zip64: only the fields the fixed record marks 0xFFFFFFFF */
      if (u16(x) != 0x0001) continue;
      if (usize == 0xFFFFFFFFUL) { usize = u64(f); f += 8; }
      if (csize == 0xFFFFFFFFUL) { csize = u64(f); f += 8; }
      if (local == 0xFFFFFFFFUL) local = u64(f);
    }
    nlen = name_len >= 4 && memcmp(c + 46 + name_len - 4, ".npy", 4) == 0 ? name_len - 4 : name_len;
    if (nlen >= sizeof a->name) nlen = sizeof a->name - 1;
    memcpy(a->name, c + 46, nlen);
    a->name[nlen] = '\0';
    if (method != 0 || (flags & 1UL)) {
      snprintf(why, sizeof why, "expected stored (uncompressed, unencrypted) entries as numpy.savez writes, got "
               "entry %s with compression method %lu%s (numpy.savez_compressed?)", a->name, method,
               (flags & 1UL) ? ", encrypted" : "");
      nm_npz_free(z);
      return fail(err, err_len, label, path, why);
    }
    if (local + 30 > z->size || u32(b + local) != SIG_LOCAL ||
        local + 30 + u16(b + local + 26) + u16(b + local + 28) + csize > z->size || csize != usize) {
      snprintf(why, sizeof why, "expected a readable .npz archive, got entry %s cut short (truncated?)", a->name);
      nm_npz_free(z);
      return fail(err, err_len, label, path, why);
    }
    data = b + local + 30 + u16(b + local + 26) + u16(b + local + 28);
    if (crc32_of(data, (size_t)csize) != crc) {
      snprintf(why, sizeof why, "expected a readable .npz archive, got entry %s with a bad CRC-32 (damaged?)", a->name);
      nm_npz_free(z);
      return fail(err, err_len, label, path, why);
    }
    if (csize < 10 || memcmp(data, "\x93NUMPY", 6) != 0 || data[6] < 1 || data[6] > 3) {
      snprintf(why, sizeof why, "expected .npy entries (format 1 to 3), got entry %s without a .npy header", a->name);
      nm_npz_free(z);
      return fail(err, err_len, label, path, why);
    }
    hlen = data[6] == 1 ? u16(data + 8) : u32(data + 8);
    hstart = data[6] == 1 ? 10 : 12;
    if (hstart + hlen > csize || !parse_header((const char *)data + hstart, hlen, a, why, sizeof why) ||
        hstart + hlen + a->count * a->itemsize != csize) {
      char msg[1400];
      if (hstart + hlen > csize || hstart + hlen + a->count * a->itemsize != csize)
        snprintf(why, sizeof why, "a .npy entry whose data fills it");
      snprintf(msg, sizeof msg, "entry %s: expected %s", a->name, why);
      nm_npz_free(z);
      return fail(err, err_len, label, path, msg);
    }
    a->data = data + hstart + hlen;
    z->count = (int)i + 1;
    c += 46 + name_len + extra_len + comment_len;
  }
  return 1;
}

const nm_npy *nm_npz_find(const nm_npz *z, const char *name) {
  int i;
  for (i = 0; i < z->count; ++i)
    if (strcmp(z->arrays[i].name, name) == 0) return &z->arrays[i];
  return NULL;
}

double nm_npy_f8(const nm_npy *a, size_t i) {
  uint64_t bits = u64(a->data + 8 * i);
  double v;
  memcpy(&v, &bits, sizeof v);
  return v;
}

int nm_npy_scalar(const nm_npy *a, double *out) {
  const char *d = a->descr;
  if (a->count != 1) return 0;
  if (strcmp(d, "<f8") == 0) { *out = nm_npy_f8(a, 0); return 1; }
  if ((d[1] == 'i' || d[1] == 'u') && (a->itemsize == 1 || a->itemsize == 2 || a->itemsize == 4 || a->itemsize == 8)) {
    uint64_t u = 0;
    size_t k;
    for (k = 0; k < a->itemsize; ++k) u |= (uint64_t)a->data[k] << (8 * k);
    if (d[1] == 'i' && a->itemsize < 8 && (u >> (8 * a->itemsize - 1))) u |= ~(uint64_t)0 << (8 * a->itemsize);
    *out = d[1] == 'i' ? (double)(int64_t)u : (double)u;
    return 1;
  }
  return 0;
}

void nm_npy_shape_text(const nm_npy *a, char *out, size_t len) {
  size_t used;
  int i;
  used = (size_t)snprintf(out, len, "(");
  for (i = 0; i < a->ndim && used < len; ++i)
    used += (size_t)snprintf(out + used, len - used, i ? ", %ld" : "%ld", a->shape[i]);
  if (used < len) snprintf(out + used, len - used, a->ndim == 1 ? ",)" : ")");
}

void nm_npz_free(nm_npz *z) {
  free(z->bytes);
  z->bytes = NULL;
  z->size = 0;
  z->count = 0;
}
