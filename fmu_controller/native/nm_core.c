/* The controller core's API (nm_core.h): an nm_instance (nm_fmi_instance.c, what both FMI layers
 * run) with a message queue in place of an importer's logger callback. */
#include <stdlib.h>
#include <string.h>

#include "nm_core.h"
#include "nm_fmi_instance.h"

struct nm_core {
  nm_instance in;  /* first: the instance's emit callback gets it back as the core */
  int count, dropped;
  int status[NM_CORE_MAX_MESSAGES];
  char *text[NM_CORE_MAX_MESSAGES];
};

/* The instance's log: queued for the host (a copy; a message that does not fit is counted). */
static void queue_message(nm_instance *in, int status, const char *category, const char *text) {
  (void)category;
  nm_core *c = (nm_core *)in;
  char *copy = c->count < NM_CORE_MAX_MESSAGES ? strdup(text ? text : "") : NULL;
  if (!copy) {
    c->dropped++;
    return;
  }
  c->status[c->count] = status;
  c->text[c->count++] = copy;
}

nm_core *nm_core_new(const char *resources, int logging_on) {
  nm_core *c = calloc(1, sizeof *c);
  if (!c) return NULL;
  char *folder = strdup(resources ? resources : "");  /* owned by the instance from here on */
  if (!folder || !nm_instance_init(&c->in, "TendonMpc", folder, queue_message, logging_on)) {
    if (!c->in.resources) free(folder);
    nm_core_free(c);
    return NULL;
  }
  return c;
}

void nm_core_clear_messages(nm_core *c) {
  for (int i = 0; i < c->count; i++) free(c->text[i]);
  c->count = c->dropped = 0;
}

void nm_core_free(nm_core *c) {
  if (!c) return;
  nm_core_clear_messages(c);
  nm_instance_release(&c->in);
  free(c);
}

int nm_core_reset(nm_core *c) { return nm_instance_reset(&c->in); }

int nm_core_variable_count(void) { return NM_VAR_COUNT; }

const char *nm_core_variable_name(int vr) { return vr >= 0 && vr < NM_VAR_COUNT ? nm_fmi2_vars[vr].name : NULL; }

int nm_core_variable_type(int vr) { return vr >= 0 && vr < NM_VAR_COUNT ? nm_fmi2_vars[vr].type : -1; }

int nm_core_variable_slot(int vr) { return vr >= 0 && vr < NM_VAR_COUNT ? nm_fmi2_vars[vr].slot : -1; }

double *nm_core_reals(nm_core *c) { return c->in.values.real; }

int *nm_core_integers(nm_core *c) { return c->in.values.integer; }

int *nm_core_booleans(nm_core *c) { return c->in.values.boolean; }

int nm_core_set_string(nm_core *c, int slot, const char *text) {
  return slot >= 0 && slot < NM_STRING_COUNT && nm_fmi_set_string_slot(&c->in.values, slot, text);
}

const char *nm_core_string(const nm_core *c, int slot) {
  return slot >= 0 && slot < NM_STRING_COUNT ? c->in.values.string[slot] : NULL;
}

int nm_core_has_horizon(int n) { return n >= 1 && n <= NM_MAX_N && nm_horizon_find(n) != NULL; }

int nm_core_max_horizon(void) { return NM_MAX_N; }

int nm_core_set_horizon(nm_core *c, const void *horizon) {
  const nm_horizon *h = horizon;
  if (!h || h->n < 1 || h->n > NM_MAX_N) return 0;
  c->in.extra_horizon = h;
  return 1;
}

int nm_core_exit_initialization(nm_core *c) { return nm_instance_exit_initialization(&c->in); }

int nm_core_do_step(nm_core *c, double t, double h) { return nm_instance_do_step(&c->in, t, h); }

int nm_core_message_count(const nm_core *c) { return c->count; }

int nm_core_message_status(const nm_core *c, int i) { return i >= 0 && i < c->count ? c->status[i] : -1; }

const char *nm_core_message_text(const nm_core *c, int i) { return i >= 0 && i < c->count ? c->text[i] : NULL; }

int nm_core_messages_dropped(const nm_core *c) { return c->dropped; }
