/* fmi2_common.c's functions beside the FMI ones (both of our FMI binaries use them). */
#ifndef FMI2_COMMON_H
#define FMI2_COMMON_H

#include <stddef.h>

/* The importer's resource location URI as a path (malloc'ed; NULL if out of memory). */
char *fmi2_path_from_uri(const char *uri);

/* The file of the FMU's resources folder holding its modelDescription.xml guid, written by the
 * build (cosim.packaging.fmu_binary.GUID_FILE). */
#define FMI2_GUID_FILE "fmu_guid.txt"

/* fmi2Instantiate's check of fmuGUID: 1 when `given` is the guid of this FMU's modelDescription.xml
 * (FMI2_GUID_FILE in `resources`); else 0 with the message naming the expected and the given GUID
 * (or why there is none to compare with) in msg. */
int fmi2_guid_matches(const char *resources, const char *given, char *msg, size_t cap);

#endif
