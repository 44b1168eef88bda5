/* TendonMpcNative3.fmu: the FMI 3.0 co-simulation interface over the native controller.
 *
 * The lifecycle and the values are nm_fmi_instance.c's and nm_fmi_values.c's, as under FMI 2.0
 * (nm_fmi2.c): the same statuses, messages and values. What is FMI 3.0's own: the instance with
 * the importer's log callback (no printf format, no instance name), the resource path (a path, no
 * URI), doStep's out-arguments (no events, no early return), the independent variable `time`.
 * get/set with arrays: nm_fmi3_values.c; the functions no co-simulation without events needs:
 * nm_fmi3_unsupported.c.
 */
#include <stdlib.h>
#include <string.h>

#include "nm_fmi3.h"

static void emit(nm_instance *core, int status, const char *category, const char *text) {
  nm_fmi3_instance *in = (nm_fmi3_instance *)core;  /* core is the first member */
  if (in->log) in->log(in->env, (fmi3Status)status, category, text);
}

/* The resources folder without its trailing separator ("" for none); malloc'ed, NULL if out of memory. */
static char *resource_folder(const char *path) {
  char *out = strdup(path ? path : "");
  if (!out) return NULL;
  size_t n = strlen(out);
  while (n > 1 && (out[n - 1] == '/' || out[n - 1] == '\\')) out[--n] = 0;
  return out;
}

static void free_instance(nm_fmi3_instance *in) {
  if (!in) return;
  nm_instance_release(&in->core);
  free(in);
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t n, const fmi3String categories[]) {
  (void)n; (void)categories;
  if (!c) return fmi3Error;
  ((nm_instance *)c)->logging_on = loggingOn;
  return fmi3OK;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
  /* not checked: the check of the FMI 2.0 layers (fmi2_common.c) is not linked into this binary,
   * which exports fmi3 functions only */
  (void)instantiationToken;
  (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
  (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
  nm_fmi3_instance *in = calloc(1, sizeof *in);
  if (!in) return NULL;
  in->env = instanceEnvironment;
  in->log = logMessage;
  if (!nm_instance_init(&in->core, instanceName, resource_folder(resourcePath), emit, loggingOn)) {
    free_instance(in);
    return NULL;
  }
  if (eventModeUsed) {  /* hasEventMode="false": the modelDescription declares no event mode */
    nm_fmi_log(&in->core, NM_FMI_ERROR, "fmi3InstantiateCoSimulation: event mode is not supported (hasEventMode=false)");
    free_instance(in);
    return NULL;
  }
  return in;
}

void fmi3FreeInstance(fmi3Instance c) { free_instance(c); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
  (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
  if (!c) return fmi3Error;
  ((nm_instance *)c)->time = startTime;
  return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
  return c ? (fmi3Status)nm_instance_exit_initialization(c) : fmi3Error;
}

/* Without event mode the instance is in step mode after initialization: nothing to do. */
fmi3Status fmi3EnterStepMode(fmi3Instance c) { return c ? fmi3OK : fmi3Error; }

fmi3Status fmi3Terminate(fmi3Instance c) { return c ? fmi3OK : fmi3Error; }

fmi3Status fmi3Reset(fmi3Instance c) {
  if (!c) return fmi3Error;
  return nm_instance_reset(c) ? fmi3OK : fmi3Error;
}

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
  (void)noSetFMUStatePriorToCurrentPoint;
  if (!c) return fmi3Error;
  nm_instance *in = c;
  int status = nm_instance_do_step(in, currentCommunicationPoint, communicationStepSize);
  if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
  if (terminateSimulation) *terminateSimulation = fmi3False;
  if (earlyReturn) *earlyReturn = fmi3False;
  /* a step taken ends at t + h; a refused one leaves the instance where it was */
  if (lastSuccessfulTime)
    *lastSuccessfulTime = currentCommunicationPoint + (status == NM_FMI_OK ? communicationStepSize : 0.0);
  return (fmi3Status)status;
}
