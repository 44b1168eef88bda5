/* Messages in Python's words (nm_text.h): the buffer, repr(float), repr(str). */
#include "nm_text.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- repr(float) ------------------------------------------------------------------------------ */

/* The p-digit decimal m * 10^e nearest to a > 0 (printf's correctly rounded %.*e). Only the
 * digits are read, never the decimal point: the text does not depend on the C locale. */
static long long nearest_digits(double a, int p, int *e) {
  char sci[40];
  snprintf(sci, sizeof sci, "%.*e", p - 1, a);
  long long m = 0;
  const char *s = sci;
  for (; *s && *s != 'e'; ++s)
    if (*s >= '0' && *s <= '9') m = 10 * m + (*s - '0');
  *e = atoi(s + 1) - (p - 1);
  return m;
}

/* a > 0 to LONG_DIGITS significant digits, correctly rounded: a = d[0].d[1]d[2]... * 10^exp10. */
#define LONG_DIGITS 40
typedef struct {
  char d[LONG_DIGITS];
  int exp10;
} nm_decimal;

static void long_digits(double a, nm_decimal *x) {
  char sci[LONG_DIGITS + 16];
  snprintf(sci, sizeof sci, "%.*e", LONG_DIGITS - 1, a);
  int n = 0;
  const char *s = sci;
  for (; *s && *s != 'e'; ++s)
    if (*s >= '0' && *s <= '9' && n < LONG_DIGITS) x->d[n++] = *s;
  x->exp10 = atoi(s + 1);
}

/* nearest_digits(a, p) from the long digits, which costs no printf of its own (the printf is
 * most of the time): their first p digits, rounded by the rest. The rest is itself rounded, so
 * a rest of exactly 5000... may stand for a little more or less than a half: printf decides. */
static long long nearest_of(const nm_decimal *x, double a, int p, int *e) {
  long long m = 0;
  for (int i = 0; i < p; ++i) m = 10 * m + (x->d[i] - '0');
  *e = x->exp10 - (p - 1);
  int half = x->d[p] - '5', rest = 0;
  for (int i = p + 1; i < LONG_DIGITS; ++i) rest |= x->d[i] != '0';
  if (half == 0 && !rest) return nearest_digits(a, p, e);
  return (half > 0 || (half == 0 && rest)) ? m + 1 : m;   /* m + 1 may be 10^p: p + 1 digits */
}

/* The double that m * 10^e (m > 0) reads as: strtod, correctly rounded, of "<m>e<e>", written
 * here rather than by snprintf (a fifth of the time) and without a decimal point (locale-free). */
static double read_as(long long m, int e) {
  char text[48], *q = text + sizeof text;
  *--q = '\0';
  for (int k = e < 0 ? -e : e; q == text + sizeof text - 1 || k > 0; k /= 10) *--q = (char)('0' + k % 10);
  if (e < 0) *--q = '-';
  *--q = 'e';
  for (; m > 0; m /= 10) *--q = (char)('0' + m % 10);
  return strtod(q, NULL);
}

/* The p-digit decimal nearest to a > 0 among those that read back as a, as *m * 10^*e; 0 if
 * none does. The correctly rounded digits m are the nearest p-digit decimal, but they may not
 * read back where a neighbour does: at a power of two the gap to the double below is half the
 * gap above, so the interval that reads back is lopsided (2^-44 reads back from
 * 5.684341886080802e-14, not from the nearer ...801e-14). The decimals that read back form an
 * interval around a, so if any does, m or its neighbour on the far side of a does (at most one of
 * m - 1, m + 1 can, and no decimal beyond them when neither does). */
static int digits_at(const nm_decimal *x, double a, int p, long long *m, int *e) {
  long long nearest = nearest_of(x, a, p, e);
  double back = read_as(nearest, *e);
  if (back == a) {
    *m = nearest;
    return 1;
  }
  long long other = back < a ? nearest + 1 : nearest - 1;   /* reading is monotone: the far side */
  if (other <= 0 || read_as(other, *e) != a) return 0;
  *m = other;
  return 1;
}

/* The shortest digits that read back as a > 0, the nearest to a among them: David Gay's mode 0,
 * which float.__repr__ uses. Returns their count, the decimal point's place in *decpt
 * (a = 0.d1d2... * 10^decpt). Taking the first precision at which the correctly rounded digits
 * read back (printf's %.*e) would give 17 digits for 46 powers of two (2^-44 among them).
 *
 * A p-digit decimal that reads back is a (p + 1)-digit one with a 0 appended: whether some
 * p-digit decimal reads back is monotone in p, so the shortest is found by bisection over
 * 1..17 (17 digits always read back), about 5 tries instead of up to 17. */
static int shortest_digits(double a, char digits[24], int *decpt) {
  nm_decimal x;
  long_digits(a, &x);
  long long m = 0;
  int e = 0, lo = 1, hi = 17, found_hi = 0;
  while (lo < hi) {
    int mid = (lo + hi) / 2;
    long long m_mid;
    int e_mid;
    if (digits_at(&x, a, mid, &m_mid, &e_mid)) {
      hi = mid;
      m = m_mid;
      e = e_mid;
      found_hi = 1;
    } else {
      lo = mid + 1;
    }
  }
  if (!found_hi && !digits_at(&x, a, 17, &m, &e)) m = nearest_digits(a, 17, &e);   /* not reached */
  int nd = snprintf(digits, 24, "%lld", m);   /* m + 1 may have p + 1 digits (10^p) */
  *decpt = e + nd;
  while (nd > 1 && digits[nd - 1] == '0') digits[--nd] = '\0';
  return nd;
}

/* float.__repr__ (float_repr_style 'short'): the shortest digits, in fixed notation when the
 * decimal exponent decpt - 1 is in [-4, 16) and as d.ddde+XX (at least two exponent digits)
 * otherwise; a whole number keeps ".0". */
void nm_float_repr(double x, char *out, size_t out_len) {
  if (out_len == 0) return;
  if (isnan(x)) { snprintf(out, out_len, "nan"); return; }
  if (isinf(x)) { snprintf(out, out_len, x > 0 ? "inf" : "-inf"); return; }
  if (x == 0.0) { snprintf(out, out_len, signbit(x) ? "-0.0" : "0.0"); return; }
  char digits[24], body[48];
  int decpt;
  int nd = shortest_digits(fabs(x), digits, &decpt);
  size_t k = 0;
  if (x < 0) body[k++] = '-';
  if (decpt > -4 && decpt <= 16) {
    if (decpt <= 0) {            /* 0.000ddd */
      body[k++] = '0';
      body[k++] = '.';
      for (int i = 0; i < -decpt; ++i) body[k++] = '0';
      for (int i = 0; i < nd; ++i) body[k++] = digits[i];
    } else if (decpt >= nd) {    /* ddd000.0 */
      for (int i = 0; i < nd; ++i) body[k++] = digits[i];
      for (int i = nd; i < decpt; ++i) body[k++] = '0';
      body[k++] = '.';
      body[k++] = '0';
    } else {                     /* dd.ddd */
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
    int e = decpt - 1;
    snprintf(body + k, sizeof body - k, "e%c%02d", e < 0 ? '-' : '+', e < 0 ? -e : e);
  }
  snprintf(out, out_len, "%s", body);
}

/* ---- the buffer -------------------------------------------------------------------------------- */

void nm_text_init(nm_text *t, char *buf, size_t cap) {
  t->buf = buf;
  t->cap = cap;
  t->len = 0;
  if (cap > 0) buf[0] = '\0';
}

void nm_text_put(nm_text *t, const char *s) {
  if (t->cap == 0) return;
  size_t n = strlen(s), room = t->cap - 1 - t->len;
  if (n > room) n = room;
  memcpy(t->buf + t->len, s, n);
  t->len += n;
  t->buf[t->len] = '\0';
}

void nm_text_printf(nm_text *t, const char *fmt, ...) {
  if (t->cap == 0) return;
  size_t room = t->cap - 1 - t->len;
  va_list ap;
  va_start(ap, fmt);
  int n = vsnprintf(t->buf + t->len, room + 1, fmt, ap);   /* writes at most room characters */
  va_end(ap);
  if (n > 0) t->len += (size_t)n < room ? (size_t)n : room;
  t->buf[t->len] = '\0';
}

void nm_text_float(nm_text *t, double x) {
  char s[32];
  nm_float_repr(x, s, sizeof s);
  nm_text_put(t, s);
}

void nm_text_floats(nm_text *t, const double *x, int n, const char *open, const char *close) {
  nm_text_put(t, open);
  for (int i = 0; i < n; ++i) {
    if (i > 0) nm_text_put(t, ", ");
    nm_text_float(t, x[i]);
  }
  if (n == 1 && open[0] == '(') nm_text_put(t, ",");
  nm_text_put(t, close);
}

/* ---- repr(str) --------------------------------------------------------------------------------- */

unsigned nm_utf8_at(const unsigned char *s, int *len) {
  int n = s[0] < 0x80 ? 1 : s[0] < 0xc2 ? 0 : s[0] < 0xe0 ? 2 : s[0] < 0xf0 ? 3 : s[0] < 0xf5 ? 4 : 0;
  for (int i = 1; i < n; ++i)
    if ((s[i] & 0xc0) != 0x80) n = 0;   /* stops at the terminator too: 0 is no continuation */
  *len = n > 0 ? n : 1;
  if (n <= 1) return s[0];
  unsigned c = s[0] & (0x7fu >> n);
  for (int i = 1; i < n; ++i) c = (c << 6) | (s[i] & 0x3fu);
  return c;
}

/* Characters beyond ASCII that str.isprintable() refuses and repr() escapes (the usual ones:
 * C1 controls, the spaces other than ' ', format characters, the line separators). */
static int unprintable(unsigned c) {
  return (c >= 0x80 && c <= 0xa0) || c == 0xad || c == 0x1680 || (c >= 0x2000 && c <= 0x200f)
         || (c >= 0x2028 && c <= 0x202f) || (c >= 0x205f && c <= 0x206f) || c == 0x3000 || c == 0xfeff
         || (c >= 0xfff9 && c <= 0xfffb);
}

/* str.__repr__: single quotes unless the text has one and no double quote; backslash escapes
 * for \\, the quote, \t \n \r, \xNN and \uNNNN for the other characters repr() escapes. Bytes
 * that are not UTF-8 are written as they are. */
void nm_text_str(nm_text *t, const char *s) {
  int quote = (strchr(s, '\'') && !strchr(s, '"')) ? '"' : '\'';
  char e[16] = {(char)quote, '\0'};
  nm_text_put(t, e);
  for (const unsigned char *c = (const unsigned char *)s; *c;) {
    int len = 1;
    unsigned u = nm_utf8_at(c, &len);
    int decoded = len > 1 || u < 0x80;
    if (u == '\\' || u == (unsigned)quote) snprintf(e, sizeof e, "\\%c", (char)u);
    else if (u == '\t') snprintf(e, sizeof e, "\\t");
    else if (u == '\n') snprintf(e, sizeof e, "\\n");
    else if (u == '\r') snprintf(e, sizeof e, "\\r");
    else if (u < 0x20 || u == 0x7f) snprintf(e, sizeof e, "\\x%02x", u);
    else if (decoded && unprintable(u)) snprintf(e, sizeof e, u < 0x100 ? "\\x%02x" : "\\u%04x", u);
    else {
      memcpy(e, c, (size_t)len);
      e[len] = '\0';
    }
    nm_text_put(t, e);
    c += len;
  }
  e[0] = (char)quote;
  e[1] = '\0';
  nm_text_put(t, e);
}

void nm_text_strs(nm_text *t, const char *const *s, int n) {
  nm_text_put(t, "[");
  for (int i = 0; i < n; ++i) {
    if (i > 0) nm_text_put(t, ", ");
    nm_text_str(t, s[i]);
  }
  nm_text_put(t, "]");
}
