/* The FMI 2.0 layer's own pieces, shared by nm_fmi2.c (lifecycle, doStep) and nm_fmi2_values.c
 * (get/set, the parameter lookup the configuration reads, the log): one instance of
 * TendonMpcNative.fmu and what it holds. Everything lives in the instance (no global mutable
 * state: several instances may share a process). */
#ifndef NM_FMI2_H
#define NM_FMI2_H

#include "fmi2Functions.h"
#include "nm_fmi2_table.h"
#include "nm_types.h"

/* The wrapper's values (tendon_mpc_fmu.TendonMpc: self._in, self._out, self._values) as one
 * array per FMI type, indexed by the table's slots. Strings are owned. */
struct nm_values {
  double real[NM_REAL_COUNT];
  int integer[NM_INT_COUNT];
  int boolean[NM_BOOL_COUNT];
  char *string[NM_STRING_COUNT];
};

typedef struct {
  char *name;
  char *resources;            /* the resources folder, a plain path ("" if the importer gave none) */
  fmi2CallbackFunctions cb;
  int logging_on;
  nm_values values;
  /* Built by exitInitializationMode; controller NULL: not initialized (or rejected). */
  int have_config, have_model;
  nm_config config;
  nm_torque_model model;
  nm_controller *controller;
  nm_step_result result;      /* filled by each step: a buffer made once, not per step */
  char rejected[NM_ERR_LEN + 64];
} nm_instance;

/* Log through the importer's logger as the Python slave's log() does: text with every '%'
 * doubled (the logger's message is a printf format); below warning only with logging on. */
void nm_fmi2_log(nm_instance *in, fmi2Status status, const char *text);
/* Every value back to what the Python slave starts with (_initial_value); strings reallocated.
 * 0 when out of memory. */
int nm_fmi2_values_init(nm_values *v);
void nm_fmi2_values_free(nm_values *v);
/* Store a copy of text in String slot `slot`; 0 when out of memory (the old value stays). */
int nm_fmi2_set_string_slot(nm_values *v, int slot, const char *text);

#endif
