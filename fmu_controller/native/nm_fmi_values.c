/* The values of a TendonMpcNative instance, shared by both FMI layers: the log, the start values,
 * the parameter lookup the configuration reads (nm_values_*), the check of a get/set's value
 * reference. Follows pythonfmu's Fmi2Slave over the variables tendon_mpc_fmu.TendonMpc registers,
 * as our Python FMU library runs them (cosim/packaging/fmu_binary/fmi2_pyslave.c). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_fmi_instance.h"

static const char *category_of(int status) {
  /* pythonfmu's log(): logStatus<Name> where it declares one, else logAll (ok has none) */
  switch (status) {
    case NM_FMI_WARNING: return "logStatusWarning";
    case NM_FMI_DISCARD: return "logStatusDiscard";
    case NM_FMI_ERROR: return "logStatusError";
    case NM_FMI_FATAL: return "logStatusFatal";
    default: return "logAll";
  }
}

/* TendonMpc.log: the category pythonfmu gives the status, the text as it is (an FMI 2.0 layer
 * escapes it for its printf-style logger). */
void nm_fmi_log(nm_instance *in, int status, const char *text) {
  if (!in || !in->emit) return;
  if (!in->logging_on && status < NM_FMI_WARNING) return;
  in->emit(in, status, category_of(status), text);
}

int nm_fmi_set_string_slot(nm_values *v, int slot, const char *text) {
  char *copy = strdup(text ? text : "");
  if (!copy) return 0;
  free(v->string[slot]);
  v->string[slot] = copy;
  return 1;
}

/* TendonMpc.__init__: self._in, self._out zeros, self._values from _initial_value. */
int nm_fmi_values_init(nm_values *v) {
  for (int vr = 0; vr < NM_VAR_COUNT; vr++) {
    const nm_fmi_var *var = &nm_fmi2_vars[vr];
    switch (var->type) {
      case NM_T_REAL: v->real[var->slot] = var->real0; break;
      case NM_T_INT: v->integer[var->slot] = var->int0; break;
      case NM_T_BOOL: v->boolean[var->slot] = var->int0 != 0; break;
      default:
        if (!nm_fmi_set_string_slot(v, var->slot, var->string0)) return 0;
    }
  }
  return 1;
}

void nm_fmi_values_free(nm_values *v) {
  for (int i = 0; i < NM_STRING_COUNT; i++) {
    free(v->string[i]);
    v->string[i] = NULL;
  }
}

/* The parameter `name` of FMI type `type`, or NULL (controller_spec looks parameters up by name). */
static const nm_fmi_var *parameter(const char *name, int type) {
  for (int vr = 0; vr < NM_VAR_COUNT; vr++) {
    const nm_fmi_var *var = &nm_fmi2_vars[vr];
    if (var->causality == NM_C_PARAMETER && var->type == type && !strcmp(var->name, name)) return var;
  }
  return NULL;
}

int nm_values_real(const nm_values *v, const char *name, double *out) {
  const nm_fmi_var *var = parameter(name, NM_T_REAL);
  if (!var) return 0;
  *out = v->real[var->slot];
  return 1;
}

int nm_values_int(const nm_values *v, const char *name, int *out) {
  const nm_fmi_var *var = parameter(name, NM_T_INT);
  if (!var) return 0;
  *out = v->integer[var->slot];
  return 1;
}

const char *nm_values_string(const nm_values *v, const char *name) {
  const nm_fmi_var *var = parameter(name, NM_T_STRING);
  return var ? v->string[var->slot] : NULL;
}

/* pythonfmu's get_ and set_ methods: the references in order; the first unknown one, one of another type
 * or (to set) an output fails the call with an error, the ones before it done. */
const nm_fmi_var *nm_fmi_lookup(nm_instance *in, const nm_fmi_var *table, unsigned n, const char *method,
                                unsigned vr, int type, const char *type_name, int to_set) {
  char msg[256];
  if (vr >= n || table[vr].count == 0) {
    snprintf(msg, sizeof msg, "%s: no variable with valueReference=%u", method, vr);
  } else if (table[vr].type != type) {
    snprintf(msg, sizeof msg, "%s: Variable with valueReference=%u is not of type %s!", method, vr, type_name);
  } else if (to_set && (table[vr].causality == NM_C_OUTPUT || table[vr].causality == NM_C_INDEPENDENT)) {
    snprintf(msg, sizeof msg, "%s: variable %s (valueReference=%u) is an %s: it cannot be set", method,
             table[vr].name, vr, table[vr].causality == NM_C_OUTPUT ? "output" : "independent variable");
  } else {
    return &table[vr];
  }
  nm_fmi_log(in, NM_FMI_ERROR, msg);
  return NULL;
}
