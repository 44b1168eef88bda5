/* fmi2Get/Set of every type for TendonMpcNative.fmu: pythonfmu's Fmi2Slave.get_ and set_ methods
 * over the scalar table (each value reference checked by nm_fmi_lookup, nm_fmi_values.c). */
#include "nm_fmi2.h"

static const char *const TYPE_NAMES[] = {"Real", "Integer", "Boolean", "String"};  /* by NM_T_* */
#define LOOKUP(method, vr, type, to_set) \
  nm_fmi_lookup(in, nm_fmi2_vars, NM_VAR_COUNT, method, vr, type, TYPE_NAMES[type], to_set)

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("get_real", vr[i], NM_T_REAL, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.real[var->slot];
  }
  return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("get_integer", vr[i], NM_T_INT, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.integer[var->slot];
  }
  return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("get_boolean", vr[i], NM_T_BOOL, 0);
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
    const nm_fmi_var *var = LOOKUP("get_string", vr[i], NM_T_STRING, 0);
    if (!var) return fmi2Error;
    v[i] = in->values.string[var->slot];
  }
  return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("set_real", vr[i], NM_T_REAL, 1);
    if (!var) return fmi2Error;
    in->values.real[var->slot] = v[i];
  }
  return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("set_integer", vr[i], NM_T_INT, 1);
    if (!var) return fmi2Error;
    in->values.integer[var->slot] = v[i];
  }
  return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("set_boolean", vr[i], NM_T_BOOL, 1);
    if (!var) return fmi2Error;
    in->values.boolean[var->slot] = v[i] != 0;
  }
  return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
  nm_instance *in = c;
  if (!in) return fmi2Error;
  for (size_t i = 0; i < n; i++) {
    const nm_fmi_var *var = LOOKUP("set_string", vr[i], NM_T_STRING, 1);
    if (!var) return fmi2Error;
    if (!nm_fmi_set_string_slot(&in->values, var->slot, v[i])) {
      nm_fmi_log(in, NM_FMI_ERROR, "set_string: out of memory");
      return fmi2Error;
    }
  }
  return fmi2OK;
}
