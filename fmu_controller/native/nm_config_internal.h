/* Internal to the configuration modules (nm_config*.c): the messages (nm_text.h, Python's text
 * of a value, so that they read exactly as the Python controller's); the path's parameters between
 * nm_config.c and nm_config_path.c; the generated parameter table's functions; the weight-preset table (nm_presets.c, written at build by
 * fmu_controller/native_presets.py from data/weight_presets.toml). */
#ifndef NM_CONFIG_INTERNAL_H
#define NM_CONFIG_INTERNAL_H

#include <stddef.h>

#include "nm_text.h"
#include "nm_types.h"

/* One weight preset: a field is set when its count is > 0 (1: a scalar, else one value per entry). */
typedef struct {
  const char *name;
  int w_p_n, w_s_n, w_t_n, w_a_n, w_sigma_n, posture_weight_n;
  double w_p[3], w_s, w_t[6], w_a[5], w_sigma[6], posture_weight;
} nm_preset;

extern const nm_preset nm_presets[];
extern const int nm_preset_count;

/* The path's FMU parameters (plant_models.paths.spec.PathSpec fields). */
typedef struct {
  const char *shape, *file;
  double radius, z, alpha_f, centre[3], axes[2], heading, tilt, corner_radius;
} nm_path_spec;

/* PathSpec.__post_init__ + build_path, the message as MpcConfig._check_path and
 * config_from_parameters word it ("parameter <name>: ..."); 0 on failure. */
int nm_config_path_build(const nm_path_spec *spec, nm_path *path, nm_text *t);
/* mpc_build.configured_posture_table: (points, NM) into table; 0 and Python's message if a point
 * is out of reach. */
int nm_config_posture(const nm_path_spec *spec, const nm_path *path, int points, double *table, nm_text *t);

/* The FMU's parameter values, read once: a missing one (the FMU layer's mistake) is named and
 * ok turns 0; the reads after it return 0 or "". */
typedef struct {
  const nm_values *v;
  nm_text *t;
  int ok;
} nm_config_reader;

double nm_config_real(nm_config_reader *r, const char *name);
int nm_config_int(nm_config_reader *r, const char *name);
const char *nm_config_string(nm_config_reader *r, const char *name);
/* "parameter <name>: ", config_from_parameters' wrapping of a field's message. */
void nm_config_at(nm_text *t, const char *parameter);
/* Whether s is one of the n choices. */
int nm_config_one_of(const char *s, const char *const *choices, int n);
/* The generated nm_config_table.c (fmu_controller/native_config_table.py): every parameter's value
 * into p, then each entry of a per-motor field finite; the field checks of MpcConfig and of
 * SupervisorConfig that the table's parameters set, in check_fields' order. 0 with Python's message. */
int nm_params_read(nm_config_reader *r, nm_params *p);
int nm_params_check_mpc(nm_text *t, const nm_params *p);
int nm_params_check_supervisor(nm_text *t, const nm_params *p);
/* The supervisor's fields into s (nm_supervisor_config's members are SupervisorConfig's fields). */
void nm_params_supervisor(const nm_params *p, nm_supervisor_config *s);
/* supervisor_from_parameters: the switch and the supervisor's checks, then its values into s. */
int nm_config_supervisor(nm_text *t, const nm_params *p, nm_supervisor_config *s);
/* The settings Python runs and the native FMU has no solver for (backend, solver_mode, w_a, w_s). */
int nm_config_native_solver(nm_text *t, const char *backend, const char *mode, const nm_config *cfg);

#endif
