/* The waypoint file of a path: plant_models/paths/waypoint_file.py (read_waypoints, its CSV
 * format and checks, the PathFileError messages naming file, row and column) and the file
 * branch of plant_models/paths/spec.py build_path. The file name is opened as given: a
 * relative name is relative to the process's working directory, as Path(path_file) is.
 *
 * The text is read as Python's Path.read_text() does (UTF-8, universal newlines), split as
 * str.splitlines() and cut into cells as csv.reader (the excel dialect) would. Differences
 * left: a file holding a NUL byte is refused (Python's csv module reads it); only ASCII digits
 * make numbers (float() also reads other scripts' digits); repr() escapes the common
 * non-printable characters beyond ASCII, not every one Unicode lists. */
#include <errno.h>
#include <locale.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_path_build.h"

#define CLOSED_TOL_M 1e-9
#define MIN_STEP_M 1e-9
static const char *const COLUMNS[4] = {"x [m]", "y [m]", "z [m]", "t [s]"};   /* POINT_COLUMNS + TIME_COLUMN */

/* ---- the text ---------------------------------------------------------------------------------- */

/* The first UTF-8 error as Python's decoder words it ("'utf-8' codec can't decode ..."), or 0. */
static int utf8_error(const unsigned char *s, size_t n, nm_text *m) {
  for (size_t i = 0; i < n;) {
    unsigned c = s[i];
    size_t need = c < 0x80 ? 0 : c >= 0xc2 && c <= 0xdf ? 1 : c >= 0xe0 && c <= 0xef ? 2 : c >= 0xf0 && c <= 0xf4 ? 3 : 9;
    if (need == 9) {
      nm_text_printf(m, "'utf-8' codec can't decode byte 0x%02x in position %zu: invalid start byte", c, i);
      return 1;
    }
    size_t k = 1;
    for (; k <= need && i + k < n; ++k) {
      unsigned lo = 0x80, hi = 0xbf, b = s[i + k];
      if (k == 1 && c == 0xe0) lo = 0xa0;
      if (k == 1 && c == 0xed) hi = 0x9f;
      if (k == 1 && c == 0xf0) lo = 0x90;
      if (k == 1 && c == 0xf4) hi = 0x8f;
      if (b < lo || b > hi) break;
    }
    if (k <= need) {
      const char *why = i + k >= n ? "unexpected end of data" : "invalid continuation byte";
      if (k == 1) nm_text_printf(m, "'utf-8' codec can't decode byte 0x%02x in position %zu: %s", c, i, why);
      else nm_text_printf(m, "'utf-8' codec can't decode bytes in position %zu-%zu: %s", i, i + k - 1, why);
      return 1;
    }
    i += need + 1;
  }
  return 0;
}

/* The length of the line break of str.splitlines at s (after universal newlines: no \r), or 0. */
static int line_break(const unsigned char *s) {
  if (*s == '\n' || *s == 0x0b || *s == 0x0c || (*s >= 0x1c && *s <= 0x1e)) return 1;
  if (s[0] == 0xc2 && s[1] == 0x85) return 2;
  if (s[0] == 0xe2 && s[1] == 0x80 && (s[2] == 0xa8 || s[2] == 0xa9)) return 3;
  return 0;
}

/* The length of the str.isspace() character at s, or 0. */
static int space_at(const unsigned char *s) {
  if (*s == ' ' || (*s >= 0x09 && *s <= 0x0d) || (*s >= 0x1c && *s <= 0x1f)) return 1;
  if (*s < 0x80) return 0;
  int len;
  unsigned c = nm_utf8_at(s, &len);
  int space = c == 0x85 || c == 0xa0 || c == 0x1680 || (c >= 0x2000 && c <= 0x200a) || c == 0x2028 || c == 0x2029
              || c == 0x202f || c == 0x205f || c == 0x3000;
  return space ? len : 0;
}

/* str.strip() in place; returns the stripped start. */
static char *strip(char *s) {
  int k;
  while ((k = space_at((unsigned char *)s)) > 0) s += k;
  size_t end = strlen(s);
  for (;;) {   /* the last character's start, then whether it is a space */
    size_t at = end;
    while (at > 0 && ((unsigned char)s[at - 1] & 0xc0) == 0x80) --at;
    if (at == 0 || space_at((unsigned char *)s + at - 1) != (int)(end - at + 1)) break;
    end = at - 1;
  }
  s[end] = '\0';
  return s;
}

/* One record of csv.reader: its number (enumerate(..., start=1)) and cells (stripped). */
typedef struct {
  int number, first, count;
} record;

typedef struct {
  char *arena;       /* the cells, each terminated */
  size_t used;
  char **cells;
  int ncells;
  record *records;
  int nrecords;
} table;

static void save_field(table *t, size_t *field_start, int *fields) {
  t->arena[t->used++] = '\0';
  t->cells[t->ncells++] = t->arena + *field_start;
  *field_start = t->used;
  ++*fields;
}

/* csv.reader (excel dialect, strict off, CPython's _csv.c states) over str.splitlines() of
 * text (n bytes, universal newlines applied). Records that _lines skips are dropped here. */
static void read_records(const char *text, size_t n, table *t) {
  enum { START_RECORD, START_FIELD, IN_FIELD, IN_QUOTED_FIELD, QUOTE_IN_QUOTED_FIELD } state = START_RECORD;
  size_t field_start = t->used, i = 0;
  int fields = 0, number = 0, first = 0;
  const unsigned char *s = (const unsigned char *)text;
  while (i < n || state == IN_QUOTED_FIELD) {
    if (i >= n) {   /* the end inside a quoted field: that field closes the record */
      save_field(t, &field_start, &fields);
      state = START_RECORD;
    } else {
      if (state == START_RECORD) {
        first = t->ncells;
        fields = 0;
      }
      size_t end = i;
      while (end < n && !line_break(s + end)) ++end;
      for (size_t j = i; j <= end; ++j) {
        int eol = j == end, c = eol ? -1 : s[j];
        if (state == START_RECORD) {
          if (eol) break;
          state = START_FIELD;
        }
        if (state == START_FIELD) {
          if (eol) { save_field(t, &field_start, &fields); state = START_RECORD; }
          else if (c == '"') state = IN_QUOTED_FIELD;
          else if (c == ',') save_field(t, &field_start, &fields);
          else { t->arena[t->used++] = (char)c; state = IN_FIELD; }
        } else if (state == IN_FIELD) {
          if (eol) { save_field(t, &field_start, &fields); state = START_RECORD; }
          else if (c == ',') { save_field(t, &field_start, &fields); state = START_FIELD; }
          else t->arena[t->used++] = (char)c;
        } else if (state == IN_QUOTED_FIELD) {
          if (eol) continue;
          if (c == '"') state = QUOTE_IN_QUOTED_FIELD;
          else t->arena[t->used++] = (char)c;
        } else {   /* QUOTE_IN_QUOTED_FIELD */
          if (c == '"') { t->arena[t->used++] = '"'; state = IN_QUOTED_FIELD; }
          else if (c == ',') { save_field(t, &field_start, &fields); state = START_FIELD; }
          else if (eol) { save_field(t, &field_start, &fields); state = START_RECORD; }
          else { t->arena[t->used++] = (char)c; state = IN_FIELD; }
        }
      }
      i = end < n ? end + line_break(s + end) : n;
    }
    if (state != START_RECORD) continue;
    ++number;   /* a record is out: _lines keeps it if it has a cell that is not blank or a comment */
    int blank = 1;
    for (int k = first; k < first + fields; ++k) {
      t->cells[k] = strip(t->cells[k]);
      if (t->cells[k][0]) blank = 0;
    }
    if (fields && !blank && t->cells[first][0] != '#') {
      record r = {number, first, fields};
      t->records[t->nrecords++] = r;
    }
  }
}

/* Path.read_text(): the bytes (NUL-terminated, in *n), with universal newlines ("\r\n" and "\r"
 * to "\n"); NULL and the message of read_waypoints's first error if it cannot. */
static char *read_text(const char *file, size_t *n, nm_text *m) {
  FILE *f = fopen(file, "rb");
  char *text = NULL, why[NM_ERR_LEN / 2] = "";
  size_t len = 0, cap = 0;
  int error = 0;
  if (!f) error = errno;
  while (f && !error) {
    if (len + 4096 + 1 > cap) {
      char *grown = realloc(text, cap = 2 * cap + 4096 + 1);
      if (!grown) { error = ENOMEM; break; }
      text = grown;
    }
    size_t got = fread(text + len, 1, cap - len - 1, f);
    len += got;
    if (got == 0) {
      if (ferror(f)) error = errno ? errno : EIO;
      break;
    }
  }
  if (f) fclose(f);
  if (!error && !text) text = malloc(1);
  if (!error && !text) error = ENOMEM;
  nm_text w;
  nm_text_init(&w, why, sizeof why);
  if (error) {   /* OSError.__str__ */
    nm_text_printf(&w, "[Errno %d] %s: ", error, strerror(error));
    nm_text_str(&w, file);
  } else if (memchr(text, '\0', len)) {
    nm_text_put(&w, "line contains NUL");
  } else if (!utf8_error((const unsigned char *)text, len, &w)) {
    size_t k = 0;
    for (size_t i = 0; i < len; ++i) {
      if (text[i] == '\r') {
        text[k++] = '\n';
        if (i + 1 < len && text[i + 1] == '\n') ++i;
      } else {
        text[k++] = text[i];
      }
    }
    text[k] = '\0';
    *n = k;
    return text;
  }
  nm_text_put(m, "expected a readable CSV file of waypoints, got ");
  nm_text_str(m, file);
  nm_text_printf(m, " (%s)", why);
  free(text);
  return NULL;
}

static int is_digit(char c) { return c >= '0' && c <= '9'; }

/* float(text) for a finite result, else NaN: Python's grammar of a decimal number (an
 * underscore only between digits; infinities and NaN come out non-finite), read by strtod
 * with the C decimal point whatever the locale. */
static double number(const char *text) {
  char buf[128];
  size_t k = 0, i = 0;
  for (; text[i]; ++i) {
    if (text[i] == '_') {
      if (i == 0 || !is_digit(text[i - 1]) || !is_digit(text[i + 1])) return NAN;
      continue;
    }
    if (k + 1 >= sizeof buf) return NAN;
    buf[k++] = text[i];
  }
  buf[k] = '\0';
  const char *s = buf;
  if (*s == '+' || *s == '-') ++s;
  int digits = 0;
  while (is_digit(*s)) ++s, ++digits;
  if (*s == '.') {
    ++s;
    while (is_digit(*s)) ++s, ++digits;
  }
  if (!digits) return NAN;   /* "inf", "nan" and the like: not finite in any case */
  if (*s == 'e' || *s == 'E') {
    ++s;
    if (*s == '+' || *s == '-') ++s;
    if (!is_digit(*s)) return NAN;
    while (is_digit(*s)) ++s;
  }
  if (*s) return NAN;
  const char *point = localeconv()->decimal_point;
  char *dot = strchr(buf, '.');
  if (dot && point && point[0] && strcmp(point, ".") != 0) {
    char local[160];
    snprintf(local, sizeof local, "%.*s%s%s", (int)(dot - buf), buf, point, dot + 1);
    return strtod(local, NULL);
  }
  return strtod(buf, NULL);
}

void nm_waypoints_free(nm_waypoints *wp) {
  free(wp->points);
  free(wp->times);
  free(wp->rows);
  wp->points = wp->times = NULL;
  wp->rows = NULL;
  wp->n = 0;
}

int nm_waypoints_closed(const nm_waypoints *wp) {
  double d[3];
  for (int j = 0; j < 3; ++j) d[j] = wp->points[3 * (wp->n - 1) + j] - wp->points[j];
  return nm_norm3(d) <= CLOSED_TOL_M;
}

/* waypoint_file._columns: each header cell's column (0..3), checked as Python does. */
static int columns(const char *file, const record *head, char **cells, int index[4], nm_text *m) {
  for (int j = 0; j < 4; ++j) index[j] = -1;
  for (int c = 0; c < head->count; ++c) {
    const char *name = cells[head->first + c];
    int which = -1, times = 0;
    for (int j = 0; j < 4; ++j)
      if (strcmp(name, COLUMNS[j]) == 0) which = j;
    for (int d = 0; d < head->count; ++d) times += strcmp(name, cells[head->first + d]) == 0;
    nm_text_printf(m, "file %s, row %d, column ", file, head->number);
    nm_text_str(m, name);
    if (which < 0) {
      nm_text_put(m, ": expected one of ");
      nm_text_strs(m, COLUMNS, 4);
      nm_text_put(m, " (name [unit])");
      return 0;
    }
    if (times > 1) {
      nm_text_printf(m, ": expected once, got %d times", times);
      return 0;
    }
    nm_text_init(m, m->buf, m->cap);
    if (index[which] < 0) index[which] = c;   /* header.index(name) */
  }
  for (int j = 0; j < 3; ++j)
    if (index[j] < 0) {
      nm_text_printf(m, "file %s, row %d: expected a column ", file, head->number);
      nm_text_str(m, COLUMNS[j]);
      nm_text_put(m, ", got columns ");
      nm_text_strs(m, (const char *const *)cells + head->first, head->count);
      return 0;
    }
  return 1;
}

/* waypoint_file._number */
static int cell_number(const char *file, const record *r, int column, char **cells, int index, double *out,
                       nm_text *m) {
  const char *text = cells[r->first + index];
  *out = number(text);
  if (isfinite(*out)) return 1;
  nm_text_printf(m, "file %s, row %d, column ", file, r->number);
  nm_text_str(m, COLUMNS[column]);
  nm_text_put(m, ": expected a finite number, got ");
  nm_text_str(m, text);
  return 0;
}

/* The checks of read_waypoints on the records after the header (body, count of them). */
static int body_checks(const char *file, const record *body, int count, char **cells, const int index[4],
                       nm_waypoints *wp, nm_text *m) {
  for (int i = 0; i < count; ++i) {
    const record *r = body + i;
    for (int j = 0; j < 3; ++j)
      if (!cell_number(file, r, j, cells, index[j], wp->points + 3 * i + j, m)) return 0;
    wp->rows[i] = r->number;
  }
  if (index[3] >= 0) {
    wp->times = malloc(sizeof(double) * (size_t)count);
    if (!wp->times) return nm_text_put(m, "out of memory"), 0;
    for (int i = 0; i < count; ++i)
      if (!cell_number(file, body + i, 3, cells, index[3], wp->times + i, m)) return 0;
    for (int i = 1; i < count; ++i)
      if (wp->times[i] - wp->times[i - 1] <= 0.0) {
        nm_text_printf(m, "file %s, row %d, column 't [s]': expected a time after the previous row's ", file,
                      wp->rows[i]);
        nm_text_float(m, wp->times[i - 1]);
        nm_text_put(m, ", got ");
        nm_text_float(m, wp->times[i]);
        return 0;
      }
  }
  for (int i = 1; i < count; ++i) {
    const double *a = wp->points + 3 * (i - 1), *b = a + 3;
    double d[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    if (sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]) < MIN_STEP_M) {   /* norm(axis=1): in turn */
      nm_text_printf(m, "file %s, row %d: expected a point apart from the previous row's, got the same point [", file,
                    wp->rows[i]);
      for (int j = 0; j < 3; ++j) {
        if (j) nm_text_put(m, ", ");
        nm_text_float(m, b[j]);
      }
      nm_text_put(m, "]");
      return 0;
    }
  }
  return 1;
}

int nm_read_waypoints(const char *file, nm_waypoints *wp, char *err, size_t err_len) {
  nm_text m;
  nm_text_init(&m, err, err_len);
  memset(wp, 0, sizeof *wp);
  size_t n = 0;
  char *text = read_text(file, &n, &m);
  if (!text) return 0;
  table t = {malloc(2 * n + 2), 0, malloc(sizeof(char *) * (2 * n + 2)), 0, malloc(sizeof(record) * (n + 2)), 0};
  int ok = 0, index[4];
  if (!t.arena || !t.cells || !t.records) {
    nm_text_put(&m, "out of memory");
    goto done;
  }
  read_records(text, n, &t);
  if (!t.nrecords) {
    nm_text_printf(&m, "file %s: expected a header with ['x [m]', 'y [m]', 'z [m]'], got an empty file", file);
    goto done;
  }
  const record *head = t.records, *body = t.records + 1;
  int count = t.nrecords - 1;
  if (!columns(file, head, t.cells, index, &m)) goto done;
  if (count < 2) {
    nm_text_printf(&m, "file %s: expected at least 2 points, got %d", file, count);
    goto done;
  }
  for (int i = 0; i < count; ++i)
    if (body[i].count != head->count) {
      nm_text_printf(&m, "file %s, row %d: expected %d cells (one per column), got %d", file, body[i].number,
                    head->count, body[i].count);
      goto done;
    }
  wp->n = count;
  wp->points = malloc(sizeof(double) * 3 * (size_t)count);
  wp->rows = malloc(sizeof(int) * (size_t)count);
  if (!wp->points || !wp->rows) {
    nm_text_put(&m, "out of memory");
    goto done;
  }
  ok = body_checks(file, body, count, t.cells, index, wp, &m);
done:
  if (!ok) nm_waypoints_free(wp);
  free(text);
  free(t.arena);
  free(t.cells);
  free(t.records);
  return ok;
}

int nm_path_build_file(const char *file, int polyline, double corner_radius_m, nm_path *path, char *err,
                       size_t err_len, int *corner_field) {
  nm_waypoints wp;
  nm_text m;
  *corner_field = 0;
  if (!nm_read_waypoints(file, &wp, err, err_len)) return 0;
  nm_text_init(&m, err, err_len);
  int closed = nm_waypoints_closed(&wp), ok = 0, segments = 0;
  double *knots = NULL, *coef = NULL;
  if (closed && wp.n < 4) {
    nm_text_printf(&m, "file %s: expected at least 3 distinct points for a closed path (its last row repeats the "
                  "first), got %d", file, wp.n - 1);
  } else if (polyline && wp.times) {
    nm_text_printf(&m, "file %s, column 't [s]': expected no times for a polyline (it runs at a constant speed; a "
                  "timed path is path_shape 'waypoints')", file);
  } else if (polyline) {
    ok = nm_rounded_polyline(wp.n, wp.points, corner_radius_m, closed, wp.rows, file, &segments, &knots, &coef, err,
                             err_len);
    *corner_field = !ok;
  } else {
    ok = wp.times ? nm_timed_spline(wp.n, wp.times, wp.points, closed, &segments, &knots, &coef)
                  : nm_arc_length_spline(wp.n, wp.points, closed, &segments, &knots, &coef);
    if (!ok) nm_text_put(&m, "out of memory building the spline");
  }
  nm_waypoints_free(&wp);
  if (!ok) return 0;
  memset(path, 0, sizeof *path);
  path->shape = NM_PATH_PIECEWISE;
  path->segments = segments;
  path->knots = knots;
  path->coef = coef;
  return 1;
}
