/* TendonMpcNative.fmu: the FMI 2.0 co-simulation interface over the native controller.
 *
 * The lifecycle and the values are nm_fmi_instance.c's and nm_fmi_values.c's (shared with the
 * FMI 3.0 layer, nm_fmi3*.c); this file holds what is FMI 2.0's own: the instance with its callback
 * struct, the printf-style logger, the resource URI, the entry points. get/set: nm_fmi2_values.c.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmi2_common.h"  /* cosim/packaging/fmu_binary: shared with the Python FMUs' binary */
#include "nm_fmi2.h"

/* TendonMpc.log + fmi2_pyslave.c emit: '%' doubled, since the FMI 2.0 logger reads the text as a format. */
static void emit(nm_instance *core, int status, const char *category, const char *text) {
  nm_fmi2_instance *in = (nm_fmi2_instance *)core;  /* core is the first member */
  if (!in->cb.logger) return;
  size_t n = 0;
  for (const char *p = text; *p; p++) n += (*p == '%') ? 2 : 1;
  char small[1024], *escaped = n < sizeof small ? small : malloc(n + 1), *o = escaped;
  if (!escaped) return;
  for (const char *p = text; *p; p++) {
    *o++ = *p;
    if (*p == '%') *o++ = '%';
  }
  *o = 0;
  in->cb.logger(in->cb.componentEnvironment, core->name, (fmi2Status)status, category, escaped);
  if (escaped != small) free(escaped);
}

static void free_instance(nm_fmi2_instance *in) {
  if (!in) return;
  nm_instance_release(&in->core);
  free(in);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String guid,
                              fmi2String resourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
  (void)visible;
  nm_fmi2_instance *in = calloc(1, sizeof *in);
  if (!in) return NULL;
  if (functions) in->cb = *functions;
  if (!nm_instance_init(&in->core, instanceName, fmi2_path_from_uri(resourceLocation), emit, loggingOn)) {
    free_instance(in);
    return NULL;
  }
  if (fmuType != fmi2CoSimulation) {
    nm_fmi_log(&in->core, NM_FMI_ERROR, "fmi2Instantiate: only co-simulation is supported");
    free_instance(in);
    return NULL;
  }
  char mismatch[1024];  /* fmuGUID checked as our Python FMU library checks it (fmi2_common.c) */
  if (!fmi2_guid_matches(in->core.resources, guid, mismatch, sizeof mismatch)) {
    nm_fmi_log(&in->core, NM_FMI_ERROR, mismatch);
    free_instance(in);
    return NULL;
  }
  return in;
}

void fmi2FreeInstance(fmi2Component c) { free_instance(c); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
  (void)n; (void)categories;
  if (!c) return fmi2Error;
  ((nm_instance *)c)->logging_on = loggingOn;
  return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
  (void)toleranceDefined; (void)tolerance; (void)startTime; (void)stopTimeDefined; (void)stopTime;
  return c ? fmi2OK : fmi2Error;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return c ? fmi2OK : fmi2Error; }

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
  return c ? (fmi2Status)nm_instance_exit_initialization(c) : fmi2Error;
}

fmi2Status fmi2Terminate(fmi2Component c) { return c ? fmi2OK : fmi2Error; }

fmi2Status fmi2Reset(fmi2Component c) {
  if (!c) return fmi2Error;
  return nm_instance_reset(c) ? fmi2OK : fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
  (void)noSetFMUStatePriorToCurrentPoint;
  return c ? (fmi2Status)nm_instance_do_step(c, t, h) : fmi2Error;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

/* Not supported, as in the Python FMU (FMU state, derivatives, asynchronous status): the shared
 * definitions of cosim/packaging/fmu_binary/fmi2_common.c, compiled in by the build. */
