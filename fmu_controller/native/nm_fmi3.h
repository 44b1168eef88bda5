/* The FMI 3.0 layer's instance: the shared one (nm_fmi_instance.h) first, so a pointer to it is
 * a pointer to the core, and the importer's log callback with its environment. */
#ifndef NM_FMI3_H
#define NM_FMI3_H

#include "fmi3Functions.h"
#include "nm_fmi_instance.h"

typedef struct {
  nm_instance core;
  fmi3InstanceEnvironment env;
  fmi3LogMessageCallback log;
} nm_fmi3_instance;

#endif
