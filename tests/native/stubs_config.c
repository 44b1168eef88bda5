/* Test-only parameter values for nm_config_from_values: a small name -> value table standing in
 * for the FMU layer's variable arrays (nm_fmi_values.c), and the layout of nm_config for ctypes. */
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

#include "nm_types.h"

enum { REAL = 0, INTEGER = 1, STRING = 2 };
#define MAX_VALUES 128

struct nm_values {
  int n;
  struct {
    char name[64];
    int type;
    double real;
    int integer;
    char text[512];
  } e[MAX_VALUES];
};

nm_values *stub_values_new(void) { return calloc(1, sizeof(nm_values)); }
void stub_values_free(nm_values *v) { free(v); }

static int slot(nm_values *v, const char *name, int type) {
  for (int i = 0; i < v->n; ++i)
    if (strcmp(v->e[i].name, name) == 0) {
      v->e[i].type = type;
      return i;
    }
  if (v->n == MAX_VALUES) return -1;
  int i = v->n++;
  strncpy(v->e[i].name, name, sizeof v->e[i].name - 1);
  v->e[i].type = type;
  return i;
}

void stub_set_real(nm_values *v, const char *name, double x) {
  int i = slot(v, name, REAL);
  if (i >= 0) v->e[i].real = x;
}
void stub_set_int(nm_values *v, const char *name, int x) {
  int i = slot(v, name, INTEGER);
  if (i >= 0) v->e[i].integer = x;
}
void stub_set_string(nm_values *v, const char *name, const char *s) {
  int i = slot(v, name, STRING);
  if (i >= 0) strncpy(v->e[i].text, s, sizeof v->e[i].text - 1);
}

static int find(const nm_values *v, const char *name, int type) {
  for (int i = 0; i < v->n; ++i)
    if (v->e[i].type == type && strcmp(v->e[i].name, name) == 0) return i;
  return -1;
}

int nm_values_real(const nm_values *v, const char *name, double *out) {
  int i = find(v, name, REAL);
  if (i < 0) return 0;
  *out = v->e[i].real;
  return 1;
}
int nm_values_int(const nm_values *v, const char *name, int *out) {
  int i = find(v, name, INTEGER);
  if (i < 0) return 0;
  *out = v->e[i].integer;
  return 1;
}
const char *nm_values_string(const nm_values *v, const char *name) {
  int i = find(v, name, STRING);
  return i < 0 ? NULL : v->e[i].text;
}

/* So the test's ctypes mirror of nm_config can be checked against the compiler's. */
size_t stub_config_size(void) { return sizeof(nm_config); }
size_t stub_config_offset_posture(void) { return offsetof(nm_config, posture); }
size_t stub_config_offset_supervisor(void) { return offsetof(nm_config, supervisor); }
size_t stub_config_offset_path(void) { return offsetof(nm_config, path); }
