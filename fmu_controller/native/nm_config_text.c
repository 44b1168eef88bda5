/* Python's text of floats and strings (repr), for messages equal to the Python controller's. */
#include "nm_config_internal.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void nm_text_init(nm_text *t, char *buf, size_t cap) {
  t->buf = buf;
  t->cap = cap;
  t->len = 0;
  if (cap > 0) buf[0] = '\0';
}

void nm_text_put(nm_text *t, const char *s) {
  if (t->cap == 0) return;
  size_t n = strlen(s);
  size_t room = t->cap - 1 - t->len;
  if (n > room) n = room;
  memcpy(t->buf + t->len, s, n);
  t->len += n;
  t->buf[t->len] = '\0';
}

void nm_text_printf(nm_text *t, const char *fmt, ...) {
  char tmp[1024];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(tmp, sizeof tmp, fmt, ap);
  va_end(ap);
  nm_text_put(t, tmp);
}

/* The shortest decimal digits that read back as x > 0 (David Gay's mode 0, which float.__repr__
 * uses): at each precision the correctly rounded digits, and, where they do not read back (the
 * lopsided rounding interval of a power of two), their neighbours one unit either side. */
static int shortest_digits(double x, char digits[24], int *decpt) {
  char sci[40], cand[48];
  for (int p = 1; p <= 17; ++p) {
    snprintf(sci, sizeof sci, "%.*e", p - 1, x);
    long long m = 0;
    const char *s = sci;
    for (; *s && *s != 'e'; ++s)
      if (*s >= '0' && *s <= '9') m = 10 * m + (*s - '0');
    int e = atoi(s + 1) - (p - 1);   /* x ~ m * 10^e */
    long long tries[3] = {m, m - 1, m + 1};
    for (int k = 0; k < 3; ++k) {
      if (tries[k] <= 0) continue;
      snprintf(cand, sizeof cand, "%llde%d", tries[k], e);
      if (strtod(cand, NULL) == x) {
        int nd = snprintf(digits, 24, "%lld", tries[k]);
        *decpt = e + nd;
        while (nd > 1 && digits[nd - 1] == '0') digits[--nd] = '\0';
        return nd;
      }
    }
  }
  int nd = snprintf(digits, 24, "%.16e", x);   /* not reached: 17 digits always read back */
  *decpt = 1;
  return nd;
}

/* float.__repr__: shortest digits, in fixed notation for decimal exponents -4 < decpt <= 16 and
 * with a two-digit signed exponent otherwise. */
void nm_float_repr(double x, char *out, size_t out_len) {
  if (isnan(x)) { snprintf(out, out_len, "nan"); return; }
  if (isinf(x)) { snprintf(out, out_len, x > 0 ? "inf" : "-inf"); return; }
  if (x == 0.0) { snprintf(out, out_len, signbit(x) ? "-0.0" : "0.0"); return; }
  int neg = x < 0;
  char digits[24];
  int decpt;
  int nd = shortest_digits(neg ? -x : x, digits, &decpt);
  char body[64];
  size_t k = 0;
  if (neg) body[k++] = '-';
  if (decpt > -4 && decpt <= 16) {
    if (decpt <= 0) {
      body[k++] = '0';
      body[k++] = '.';
      for (int i = 0; i < -decpt; ++i) body[k++] = '0';
      for (int i = 0; i < nd; ++i) body[k++] = digits[i];
    } else if (decpt >= nd) {
      for (int i = 0; i < nd; ++i) body[k++] = digits[i];
      for (int i = nd; i < decpt; ++i) body[k++] = '0';
      body[k++] = '.';
      body[k++] = '0';
    } else {
      for (int i = 0; i < decpt; ++i) body[k++] = digits[i];
      body[k++] = '.';
      for (int i = decpt; i < nd; ++i) body[k++] = digits[i];
    }
    body[k] = '\0';
  } else {
    body[k++] = digits[0];
    if (nd > 1) {
      body[k++] = '.';
      for (int i = 1; i < nd; ++i) body[k++] = digits[i];
    }
    body[k] = '\0';
    int e = decpt - 1;
    snprintf(body + k, sizeof body - k, "e%c%02d", e < 0 ? '-' : '+', e < 0 ? -e : e);
  }
  snprintf(out, out_len, "%s", body);
}

void nm_text_float(nm_text *t, double x) {
  char s[40];
  nm_float_repr(x, s, sizeof s);
  nm_text_put(t, s);
}

/* str.__repr__ for the ASCII range: single quotes unless the text has one and no double quote,
 * backslash escapes for \\, the quote, \t \n \r and \xNN for other control characters. Bytes
 * from 0x80 (UTF-8) are written as they are, which is Python's text for printable characters
 * (Python escapes the few non-printable ones, e.g. U+00A0, as \xa0; this does not). */
void nm_text_str(nm_text *t, const char *s) {
  int quote = (strchr(s, '\'') && !strchr(s, '"')) ? '"' : '\'';
  char q[2] = {(char)quote, '\0'};
  nm_text_put(t, q);
  for (const unsigned char *c = (const unsigned char *)s; *c; ++c) {
    char e[8];
    if (*c == '\\') snprintf(e, sizeof e, "\\\\");
    else if (*c == quote) snprintf(e, sizeof e, "\\%c", quote);
    else if (*c == '\t') snprintf(e, sizeof e, "\\t");
    else if (*c == '\n') snprintf(e, sizeof e, "\\n");
    else if (*c == '\r') snprintf(e, sizeof e, "\\r");
    else if (*c < 0x20 || *c == 0x7f) snprintf(e, sizeof e, "\\x%02x", *c);
    else { e[0] = (char)*c; e[1] = '\0'; }
    nm_text_put(t, e);
  }
  nm_text_put(t, q);
}

/* repr of a list ("[", "]") or tuple ("(", ")") of floats (a 1-tuple keeps its comma). */
void nm_text_floats(nm_text *t, const double *x, int n, const char *open, const char *close) {
  nm_text_put(t, open);
  for (int i = 0; i < n; ++i) {
    if (i > 0) nm_text_put(t, ", ");
    nm_text_float(t, x[i]);
  }
  if (n == 1 && open[0] == '(') nm_text_put(t, ",");
  nm_text_put(t, close);
}
