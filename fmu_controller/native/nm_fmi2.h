/* The FMI 2.0 layer's instance: the shared one (nm_fmi_instance.h) first, so a pointer to it is
 * a pointer to the core, and the importer's callbacks. */
#ifndef NM_FMI2_H
#define NM_FMI2_H

#include "fmi2Functions.h"
#include "nm_fmi_instance.h"

typedef struct {
  nm_instance core;
  fmi2CallbackFunctions cb;
} nm_fmi2_instance;

#endif
