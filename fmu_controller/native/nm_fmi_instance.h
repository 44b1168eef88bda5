/* What both FMI layers of the native controller share (nm_fmi2*.c: FMI 2.0, TendonMpcNative.fmu;
 * nm_fmi3*.c: FMI 3.0, TendonMpcNative3.fmu): one instance and what it holds, its lifecycle
 * (nm_fmi_instance.c: initialization builds the controller, a step runs it and writes the outputs)
 * and its values (nm_fmi_values.c: the table's slots, the parameter lookup the configuration reads,
 * the checks of a get/set's value reference, the log). No FMI header here: statuses are FMI's
 * numbers (fmi2Status and fmi3Status agree from OK to Fatal) and each layer logs through its
 * importer's callback. Everything lives in the instance (no global mutable state: several
 * instances may share a process). */
#ifndef NM_FMI_INSTANCE_H
#define NM_FMI_INSTANCE_H

#include "nm_fmi_table.h"
#include "nm_types.h"

enum { NM_FMI_OK = 0, NM_FMI_WARNING = 1, NM_FMI_DISCARD = 2, NM_FMI_ERROR = 3, NM_FMI_FATAL = 4 };

/* The wrapper's values (tendon_mpc_fmu.TendonMpc: self._in, self._out, self._values) as one
 * array per FMI type, indexed by the table's slots. Strings are owned. */
struct nm_values {
  double real[NM_REAL_COUNT];
  int integer[NM_INT_COUNT];
  int boolean[NM_BOOL_COUNT];
  char *string[NM_STRING_COUNT];
};

typedef struct nm_instance nm_instance;
/* The layer's log: hands one message to the importer's callback (its category: pythonfmu's). */
typedef void (*nm_emit_fn)(nm_instance *in, int status, const char *category, const char *text);

struct nm_instance {
  char *name;
  char *resources;            /* the resources folder, a plain path ("" if the importer gave none) */
  nm_emit_fn emit;
  int logging_on;
  double time;                /* the last communication point reached (FMI 3.0's independent variable) */
  nm_values values;
  /* Built by exitInitializationMode; controller NULL: not initialized (or rejected). */
  int have_config, have_model;
  nm_config config;
  nm_torque_model model;
  nm_controller *controller;
  const nm_horizon *extra_horizon; /* a horizon the host loaded (nm_core_set_horizon), or NULL */
  nm_step_result result;      /* filled by each step: a buffer made once, not per step */
  char rejected[NM_ERR_LEN + 64];
};

/* Fill a zeroed instance (the layer allocates it, maybe inside its own struct): copies of name
 * (default "TendonMpcNative") and resources (owned), the values at their start. 0 when out of memory
 * (then nm_instance_release frees what was made). */
int nm_instance_init(nm_instance *in, const char *name, char *resources, nm_emit_fn emit, int logging_on);
/* Free what the instance owns (not the instance itself). */
void nm_instance_release(nm_instance *in);
/* TendonMpc.__init__ again (reset): the controller released, every value at its start. 0 when out of memory. */
int nm_instance_reset(nm_instance *in);
/* TendonMpc.exit_initialization_mode: NM_FMI_OK, or NM_FMI_ERROR with the rejection logged. */
int nm_instance_exit_initialization(nm_instance *in);
/* TendonMpc.do_step(t, h): a refusal's status (logged), or NM_FMI_OK after one controller step. */
int nm_instance_do_step(nm_instance *in, double t, double h);

/* Log as the Python slave's log() does: below warning only with logging on. */
void nm_fmi_log(nm_instance *in, int status, const char *text);
/* Every value back to what the Python slave starts with (_initial_value); strings reallocated.
 * 0 when out of memory. */
int nm_fmi_values_init(nm_values *v);
void nm_fmi_values_free(nm_values *v);
/* Store a copy of text in String slot `slot`; 0 when out of memory (the old value stays). */
int nm_fmi_set_string_slot(nm_values *v, int slot, const char *text);
/* pythonfmu's check of one value reference of a get/set: the table's row, or NULL with the error
 * logged (no such variable, another type, or to set an output). type_name: the layer's name of
 * `type` for the message ("Real" in FMI 2.0, "Float64" in FMI 3.0). */
const nm_fmi_var *nm_fmi_lookup(nm_instance *in, const nm_fmi_var *table, unsigned n, const char *method,
                                unsigned vr, int type, const char *type_name, int to_set);

#endif
