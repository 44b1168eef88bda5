/* fmi3Get/Set of Float64, Int32, Boolean and String for TendonMpcNative3.fmu, arrays included.
 *
 * The FMI 3.0 table (nm_fmi3_vars, indexed by value reference) gives each variable its first slot
 * and its element count in the same per-type arrays the FMI 2.0 layer uses; an array's elements
 * go out and in as one block, in the table's order (the plan's row-major). Every reference is
 * checked (nm_fmi_lookup) and the elements counted before any value moves, so a call fails whole:
 * nValues must be exactly the elements of the references given. */
#include <stdbool.h>
#include <stdio.h>
#include <string.h>

#include "nm_fmi3.h"

static const char *const TYPE_NAMES[] = {"Float64", "Int32", "Boolean", "String"};  /* by NM_T_* */

/* 1 when every reference is a variable of `type` (settable, with to_set) and their elements are
 * nValues in all; else 0 with the error logged. */
static int checked(nm_instance *in, const char *method, const fmi3ValueReference vr[], size_t nvr, int type,
                   int to_set, size_t nValues) {
  if (!in) return 0;
  size_t elements = 0;
  for (size_t i = 0; i < nvr; i++) {
    const nm_fmi_var *var = nm_fmi_lookup(in, nm_fmi3_vars, NM_FMI3_VR_COUNT, method, vr[i], type, TYPE_NAMES[type],
                                          to_set);
    if (!var) return 0;
    elements += (size_t)var->count;
  }
  if (elements != nValues) {
    char msg[160];
    snprintf(msg, sizeof msg, "%s: the %zu value references have %zu values, nValues is %zu", method, nvr, elements,
             nValues);
    nm_fmi_log(in, NM_FMI_ERROR, msg);
    return 0;
  }
  return 1;
}

/* Each reference's row, in order, with k the index of its first value: the loop of every get and set. */
#define FOR_EACH_VALUE(var, k) \
  for (size_t i_ = 0, k = 0; i_ < nvr; k += (size_t)nm_fmi3_vars[vr[i_]].count, i_++) \
    for (const nm_fmi_var *var = &nm_fmi3_vars[vr[i_]]; var; var = NULL)

fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                          size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3GetFloat64", vr, nvr, NM_T_REAL, 0, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    if (var->causality == NM_C_INDEPENDENT) values[k] = in->time;
    else memcpy(&values[k], &in->values.real[var->slot], (size_t)var->count * sizeof(double));
  }
  return fmi3OK;
}

fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Int32 values[], size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3GetInt32", vr, nvr, NM_T_INT, 0, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    for (int e = 0; e < var->count; e++) values[k + e] = in->values.integer[var->slot + e];
  }
  return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Boolean values[],
                          size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3GetBoolean", vr, nvr, NM_T_BOOL, 0, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    for (int e = 0; e < var->count; e++) values[k + e] = in->values.boolean[var->slot + e] != 0;
  }
  return fmi3OK;
}

/* The pointers stay valid until the string is set or computed again (the next step's fault_reason). */
fmi3Status fmi3GetString(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3String values[],
                         size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3GetString", vr, nvr, NM_T_STRING, 0, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    for (int e = 0; e < var->count; e++) values[k + e] = in->values.string[var->slot + e];
  }
  return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 values[],
                          size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3SetFloat64", vr, nvr, NM_T_REAL, 1, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    memcpy(&in->values.real[var->slot], &values[k], (size_t)var->count * sizeof(double));
  }
  return fmi3OK;
}

fmi3Status fmi3SetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 values[],
                        size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3SetInt32", vr, nvr, NM_T_INT, 1, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    for (int e = 0; e < var->count; e++) in->values.integer[var->slot + e] = values[k + e];
  }
  return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Boolean values[],
                          size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3SetBoolean", vr, nvr, NM_T_BOOL, 1, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    for (int e = 0; e < var->count; e++) in->values.boolean[var->slot + e] = values[k + e] ? 1 : 0;
  }
  return fmi3OK;
}

fmi3Status fmi3SetString(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3String values[],
                         size_t nValues) {
  nm_instance *in = c;
  if (!checked(in, "fmi3SetString", vr, nvr, NM_T_STRING, 1, nValues)) return fmi3Error;
  FOR_EACH_VALUE(var, k) {
    for (int e = 0; e < var->count; e++) {
      if (!nm_fmi_set_string_slot(&in->values, var->slot + e, values[k + e])) {
        nm_fmi_log(in, NM_FMI_ERROR, "fmi3SetString: out of memory");
        return fmi3Error;
      }
    }
  }
  return fmi3OK;
}
