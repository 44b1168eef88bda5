/* fmi2_common.c's functions beside the FMI ones (both of our FMI binaries use them). */
#ifndef FMI2_COMMON_H
#define FMI2_COMMON_H

/* The importer's resource location URI as a path (malloc'ed; NULL if out of memory). */
char *fmi2_path_from_uri(const char *uri);

#endif
