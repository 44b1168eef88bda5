/* The values of a TendonMpcNative instance: fmi2Get/Set of every type, the parameter lookup the
 * configuration reads (nm_values_*), the log. Follows pythonfmu's Fmi2Slave.get_ and set_ methods over the
 * variables tendon_mpc_fmu.TendonMpc registers, as our Python FMU library runs them
 * (cosim/packaging/fmu_binary/fmi2_pyslave.c). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nm_fmi2.h"

static const char *category_of(fmi2Status status) {
  /* pythonfmu's log(): logStatus<Name> where it declares one, else logAll (ok has none) */
  switch (status) {
    case fmi2Warning: return "logStatusWarning";
    case fmi2Discard: return "logStatusDiscard";
    case fmi2Error: return "logStatusError";
    case fmi2Fatal: return "logStatusFatal";
    default: return "logAll";
  }
}

/* TendonMpc.log + fmi2_pyslave.c emit: '%' doubled, since the logger reads the text as a format. */
void nm_fmi2_log(nm_instance *in, fmi2Status status, const char *text) {
  if (!in || !in->cb.logger) return;
  if (!in->logging_on && status < fmi2Warning) return;
  size_t n = 0;
  for (const char *p = text; *p; p++) n += (*p == '%') ? 2 : 1;
  char small[1024], *escaped = n < sizeof small ? small : malloc(n + 1), *o = escaped;
  if (!escaped) return;
  for (const char *p = text; *p; p++) {
    *o++ = *p;
    if (*p == '%') *o++ = '%';
  }
  *o = 0;
  in->cb.logger(in->cb.componentEnvironment, in->name, status, category_of(status), escaped);
  if (escaped != small) free(escaped);
}

int nm_fmi2_set_string_slot(nm_values *v, int slot, const char *text) {
  char *copy = strdup(text ? text : "");
  if (!copy) return 0;
  free(v->string[slot]);
  v->string[slot] = copy;
  return 1;
}

/* TendonMpc.__init__: self._in, self._out zeros, self._values from _initial_value. */
int nm_fmi2_values_init(nm_values *v) {
  for (int vr = 0; vr < NM_VAR_COUNT; vr++) {
    const nm_fmi2_var *var = &nm_fmi2_vars[vr];
    switch (var->type) {
      case NM_T_REAL: v->real[var->slot] = var->real0; break;
      case NM_T_INT: v->integer[var->slot] = var->int0; break;
      case NM_T_BOOL: v->boolean[var->slot] = var->int0 != 0; break;
      default:
        if (!nm_fmi2_set_string_slot(v, var->slot, var->string0)) return 0;
    }
  }
  return 1;
}

void nm_fmi2_values_free(nm_values *v) {
  for (int i = 0; i < NM_STRING_COUNT; i++) {
    free(v->string[i]);
    v->string[i] = NULL;
  }
}

/* The parameter `name` of FMI type `type`, or NULL (controller_spec looks parameters up by name). */
static const nm_fmi2_var *parameter(const char *name, int type) {
  for (int vr = 0; vr < NM_VAR_COUNT; vr++) {
    const nm_fmi2_var *var = &nm_fmi2_vars[vr];
    if (var->causality == NM_C_PARAMETER && var->type == type && !strcmp(var->name, name)) return var;
  }
  return NULL;
}

int nm_values_real(const nm_values *v, const char *name, double *out) {
  const nm_fmi2_var *var = parameter(name, NM_T_REAL);
  if (!var) return 0;
  *out = v->real[var->slot];
  return 1;
}

int nm_values_int(const nm_values *v, const char *name, int *out) {
  const nm_fmi2_var *var = parameter(name, NM_T_INT);
  if (!var) return 0;
  *out = v->integer[var->slot];
  return 1;
}

const char *nm_values_string(const nm_values *v, const char *name) {
  const nm_fmi2_var *var = parameter(name, NM_T_STRING);
  return var ? v->string[var->slot] : NULL;
}

static const char *type_name(int type) {
  return type == NM_T_REAL ? "Real" : type == NM_T_INT ? "Integer" : type == NM_T_BOOL ? "Boolean" : "String";
}

/* pythonfmu's get_ and set_ methods: the references in order; the first unknown one, one of another type
 * or (to set) an output fails the call with fmi2Error, the ones before it done. */
static const nm_fmi2_var *lookup(nm_instance *in, const char *method, fmi2ValueReference vr, int type, int to_set) {
  char msg[256];
  if (vr >= NM_VAR_COUNT) {
    snprintf(msg, sizeof msg, "%s: no variable with valueReference=%u", method, (unsigned)vr);
  } else if (nm_fmi2_vars[vr].type != type) {
    snprintf(msg, sizeof msg, "%s: Variable with valueReference=%u is not of type %s!", method, (unsigned)vr,
             type_name(type));
  } else if (to_set && nm_fmi2_vars[vr].causality == NM_C_OUTPUT) {
    snprintf(msg, sizeof msg, "%s: variable %s (valueReference=%u) is an output: it cannot be set", method,
             nm_fmi2_vars[vr].name, (unsigned)vr);
  } else {
    return &nm_fmi2_vars[vr];
  }
  nm_fmi2_log(in, fmi2Error, msg);
  return NULL;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "get_real", vr[i], NM_T_REAL, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.real[var->slot];
  }
  return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "get_integer", vr[i], NM_T_INT, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.integer[var->slot];
  }
  return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "get_boolean", vr[i], NM_T_BOOL, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.boolean[var->slot] ? fmi2True : fmi2False;
  }
  return fmi2OK;
}

/* The pointers stay valid until the string is set or computed again (the next step's fault_reason). */
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "get_string", vr[i], NM_T_STRING, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.string[var->slot];
  }
  return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "set_real", vr[i], NM_T_REAL, 1);
    if (!var) return fmi2Error;
    in->values.real[var->slot] = v[i];
  }
  return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "set_integer", vr[i], NM_T_INT, 1);
    if (!var) return fmi2Error;
    in->values.integer[var->slot] = v[i];
  }
  return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "set_boolean", vr[i], NM_T_BOOL, 1);
    if (!var) return fmi2Error;
    in->values.boolean[var->slot] = v[i] != 0;
  }
  return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi2_var *var = lookup(in, "set_string", vr[i], NM_T_STRING, 1);
    if (!var) return fmi2Error;
    if (!nm_fmi2_set_string_slot(&in->values, var->slot, v[i])) {
      nm_fmi2_log(in, fmi2Error, "set_string: out of memory");
      return fmi2Error;
    }
  }
  return fmi2OK;
}
