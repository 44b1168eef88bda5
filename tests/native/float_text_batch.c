/* Many values through nm_float_repr in one call, for tests/native/test_float_text.py (a ctypes
 * call per value would cost more than the formatting). */
#include <stddef.h>
#include <string.h>

#include "nm_text.h"

/* repr(x[i]) for i < n, each followed by '\n', into out (room for 32 bytes a value); returns the
 * length written. */
size_t float_text_batch(const double *x, size_t n, char *out) {
  size_t len = 0;
  for (size_t i = 0; i < n; ++i) {
    nm_float_repr(x[i], out + len, 31);
    len += strlen(out + len);
    out[len++] = '\n';
  }
  return len;
}

/* nm_text_str(s) into out (cap bytes, always terminated); returns the length. */
size_t text_str(const char *s, char *out, size_t cap) {
  nm_text t;
  nm_text_init(&t, out, cap);
  nm_text_str(&t, s);
  return t.len;
}

/* "<put><float x><put>" through a buffer of cap bytes, to check the cut at the end of it. */
size_t text_cut(double x, char *out, size_t cap) {
  nm_text t;
  nm_text_init(&t, out, cap);
  nm_text_printf(&t, "x = %s", "");
  nm_text_float(&t, x);
  nm_text_put(&t, " s");
  return t.len;
}
