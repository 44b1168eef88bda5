/* The controller core's API for a host that is not an FMI importer: TendonMpc.fmu's Python
 * wrapper (fmu_controller/tendon_mpc_fmu.py) and the Python API, through the cffi binding that
 * fmu_controller/core_binding.py generates from this header, and nothing else. TendonMpcNative.fmu's
 * FMI layers (nm_fmi2*.c, nm_fmi3*.c) run the same instance (nm_fmi_instance.c) directly.
 *
 * Why an opaque instance and flat arrays: a host keeps no copy of any C struct, so nothing has to
 * be kept in step with nm_types.h. The values are the variable table's (controller_spec.VARIABLES,
 * generated into nm_fmi_table.h): one array per FMI type, indexed by a variable's slot; the host
 * reads each value reference's name, type and slot from the library itself (nm_core_variable_*).
 *
 * The calls' statuses are FMI's numbers (0 OK, 1 warning, 2 discard, 3 error, 4 fatal). What an
 * FMI layer would log goes into the instance's message queue, in order, for the host to read
 * after each call (nm_core_message_*) and clear.
 *
 * The binding's declarations are this header's lines without the preprocessor's (an integer
 * #define stays: cffi reads it as a constant) and without NM_CORE_API, which exports a function
 * from the library (built with -fvisibility=hidden): keep every declaration on lines of its own. */
#ifndef NM_CORE_H
#define NM_CORE_H

#include <stddef.h>

#if defined(_WIN32)
#define NM_CORE_API __declspec(dllexport)
#else
#define NM_CORE_API __attribute__((visibility("default")))
#endif

typedef struct nm_core nm_core;

/* A new instance, every value at its start. resources: the folder that holds the shipped torque
 * model (torque_ann.npz), read when the parameter model_file is empty. NULL when out of memory. */
NM_CORE_API nm_core *nm_core_new(const char *resources, int logging_on);
NM_CORE_API void nm_core_free(nm_core *c);
/* Every value back to its start, the controller released (FMI's reset). 0 when out of memory. */
NM_CORE_API int nm_core_reset(nm_core *c);

/* The variable table: its length, and per value reference its name, type (0 Real, 1 Integer,
 * 2 Boolean, 3 String) and slot in that type's array. Name NULL past the end. */
NM_CORE_API int nm_core_variable_count(void);
NM_CORE_API const char *nm_core_variable_name(int vr);
NM_CORE_API int nm_core_variable_type(int vr);
NM_CORE_API int nm_core_variable_slot(int vr);

/* The value arrays (Boolean as 0/1), written and read in place between calls. */
NM_CORE_API double *nm_core_reals(nm_core *c);
NM_CORE_API int *nm_core_integers(nm_core *c);
NM_CORE_API int *nm_core_booleans(nm_core *c);
/* Strings are owned by the instance: set copies the text (0 when out of memory). */
NM_CORE_API int nm_core_set_string(nm_core *c, int slot, const char *text);
NM_CORE_API const char *nm_core_string(const nm_core *c, int slot);

/* Horizons: whether n is compiled into the library, the largest any instance can run, and a
 * horizon for this instance from a library of its generated code the host compiled
 * (fmu_controller/core_horizons.py: horizon is what that library's nm_horizon_find(n) returns,
 * and must outlive the instance). 0 when horizon is NULL or its n is out of range. */
NM_CORE_API int nm_core_has_horizon(int n);
NM_CORE_API int nm_core_max_horizon(void);
NM_CORE_API int nm_core_set_horizon(nm_core *c, const void *horizon);

/* FMI's exitInitializationMode: builds the configuration from the parameters, loads the torque
 * model and creates the controller; 3 (error) with the reason queued when it rejects them. */
NM_CORE_API int nm_core_exit_initialization(nm_core *c);
/* FMI's doStep(t, h): one controller step, the outputs written; 3 (error) with the reason queued
 * when the step is refused (not initialized, a step size other than the fixed step). */
NM_CORE_API int nm_core_do_step(nm_core *c, double t, double h);

/* The queued messages since the last clear: status and text of each, in order. At most
 * NM_CORE_MAX_MESSAGES are kept; dropped counts the ones that did not fit. */
#define NM_CORE_MAX_MESSAGES 32
NM_CORE_API int nm_core_message_count(const nm_core *c);
NM_CORE_API int nm_core_message_status(const nm_core *c, int i);
NM_CORE_API const char *nm_core_message_text(const nm_core *c, int i);
NM_CORE_API int nm_core_messages_dropped(const nm_core *c);
NM_CORE_API void nm_core_clear_messages(nm_core *c);

#endif
