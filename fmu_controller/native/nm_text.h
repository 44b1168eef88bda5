/* Messages in Python's words: a text written into a fixed buffer, and Python's repr of the values
 * it names (float, str, lists of them), so that the native FMU's messages read exactly as the
 * Python controller's and plant_models' (MpcConfigError, PathFileError, refuse_step).
 *
 * The one float formatter of the native code (nm_float_repr) is checked against Python's repr on
 * every power of two and on a million random doubles (tests/native/test_float_text.py). */
#ifndef NM_TEXT_H
#define NM_TEXT_H

#include <stddef.h>

/* repr(float(x)) into out, always terminated (cut if out_len is below 25: the longest repr,
 * "-2.2250738585072014e-308", has 24 characters). Independent of the C locale. */
void nm_float_repr(double x, char *out, size_t out_len);

/* A message being written into (buf, cap): always terminated, cut (never overrun) when long. */
typedef struct {
  char *buf;
  size_t len, cap;
} nm_text;

void nm_text_init(nm_text *t, char *buf, size_t cap);
void nm_text_put(nm_text *t, const char *s);
void nm_text_printf(nm_text *t, const char *fmt, ...)
#if defined(__GNUC__)  /* gnu_printf: the C99 formats (%zu), also on mingw (__USE_MINGW_ANSI_STDIO) */
    __attribute__((format(gnu_printf, 2, 3)))
#endif
    ;
void nm_text_float(nm_text *t, double x);       /* repr(float(x)) */
void nm_text_str(nm_text *t, const char *s);    /* repr(str) of UTF-8 text */
/* repr of a list ("[", "]") or tuple ("(", ")") of floats (a 1-tuple keeps its comma). */
void nm_text_floats(nm_text *t, const double *x, int n, const char *open, const char *close);
/* repr of a list of n strings: "['a', 'b']". */
void nm_text_strs(nm_text *t, const char *const *s, int n);

/* The code point of the UTF-8 sequence at s and its length in *len; a byte that starts no
 * complete sequence is taken alone as its own value (a String parameter need not be UTF-8:
 * Python could not have decoded it, so there is no text of its to match). Reads nothing past
 * the terminator. */
unsigned nm_utf8_at(const unsigned char *s, int *len);

#endif
