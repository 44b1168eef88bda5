/* The configured path: plant_models/paths/spec.py PathSpec's checks and build_path (trig.Circle,
 * trig.Ellipse, and a waypoint file's path by nm_path_file.c), worded as MpcConfig._check_path and
 * config_from_parameters report them, and mpc_build.configured_posture_table's message. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "nm_config_internal.h"
#include "nm_path_build.h"
#include "nm_types.h"

/* The FMU parameter of each PathSpec field (spec.PATH_PARAMETERS), for "parameter <name>: ". */
static void at(nm_text *t, const char *parameter) { nm_text_printf(t, "parameter %s: ", parameter); }

/* spec._finite / spec._positive: the message starts with the field, so _check_path keeps it. */
static int finite_field(nm_text *t, const char *parameter, const char *where, double value, int positive) {
  if (!isfinite(value)) {
    at(t, parameter);
    nm_text_printf(t, "%s: expected a finite number, got ", where);
    nm_text_float(t, value);
    return 0;
  }
  if (positive && value <= 0.0) {
    at(t, parameter);
    nm_text_printf(t, "%s: expected a finite number > 0, got ", where);
    nm_text_float(t, value);
    return 0;
  }
  return 1;
}

/* trig.ellipse_axes: u = a [ch, sh, 0], v = b [-sh ct, ch ct, st]. */
static void ellipse_axes(const double axes[2], double heading, double tilt, double u[3], double v[3]) {
  double a = axes[0], b = axes[1];
  double ch = cos(heading), sh = sin(heading), ct = cos(tilt), st = sin(tilt);
  u[0] = a * ch;
  u[1] = a * sh;
  u[2] = a * 0.0;
  v[0] = b * (-sh * ct);
  v[1] = b * (ch * ct);
  v[2] = b * st;
}

int nm_config_path_build(const nm_path_spec *s, nm_path *path, nm_text *t) {
  static const char *const shapes[4] = {"circle", "ellipse", "polyline", "waypoints"};
  int shape = -1;
  for (int i = 0; i < 4; ++i)
    if (strcmp(s->shape, shapes[i]) == 0) shape = i;
  if (shape < 0) {
    at(t, "path_shape");
    nm_text_put(t, "path_shape: expected one of ['circle', 'ellipse', 'polyline', 'waypoints'], got ");
    nm_text_str(t, s->shape);
    return 0;
  }
  if (!finite_field(t, "path_radius", "path_radius_m", s->radius, 1)
      || !finite_field(t, "corner_radius", "path_corner_radius_m", s->corner_radius, 1)
      || !finite_field(t, "path_z", "path_z_m", s->z, 0)
      || !finite_field(t, "alpha_f", "path_alpha_f_rad", s->alpha_f, 0)
      || !finite_field(t, "ellipse_heading", "path_ellipse_heading_rad", s->heading, 0)
      || !finite_field(t, "ellipse_tilt", "path_ellipse_tilt_rad", s->tilt, 0)
      || !finite_field(t, "ellipse_x", "path_ellipse_centre_m[0]", s->centre[0], 0)
      || !finite_field(t, "ellipse_y", "path_ellipse_centre_m[1]", s->centre[1], 0)
      || !finite_field(t, "ellipse_z", "path_ellipse_centre_m[2]", s->centre[2], 0)
      || !finite_field(t, "ellipse_a", "path_ellipse_axes_m[0]", s->axes[0], 1)
      || !finite_field(t, "ellipse_b", "path_ellipse_axes_m[1]", s->axes[1], 1))
    return 0;
  /* PathSpec._check_file */
  int file_shape = shape >= 2;
  if (file_shape && !s->file[0]) {
    at(t, "path_file");
    nm_text_printf(t, "path_file: expected the waypoint CSV of the %s path, got ''", s->shape);
    return 0;
  }
  if (!file_shape && s->file[0]) {
    at(t, "path_file");
    nm_text_put(t, "path_file: expected '' for path_shape ");
    nm_text_str(t, s->shape);
    nm_text_put(t, " (a file gives the points of a path_shape in ['polyline', 'waypoints']), got ");
    nm_text_str(t, s->file);
    return 0;
  }
  memset(path, 0, sizeof *path);
  if (file_shape) {   /* build_path's file branch; its PathError's field names the parameter */
    char msg[NM_ERR_LEN];
    int corner = 0;
    if (nm_path_build_file(s->file, shape == 2, s->corner_radius, path, msg, sizeof msg, &corner)) return 1;
    at(t, corner ? "corner_radius" : "path_file");
    if (!corner) nm_text_put(t, "path_file: ");   /* _check_path: the text does not start with the field */
    nm_text_put(t, msg);
    return 0;
  }
  /* build_path: trig.Circle / trig.Ellipse keep float() of their arguments */
  path->alpha_f = s->alpha_f;
  if (shape == 0) {
    path->shape = NM_PATH_CIRCLE;
    path->radius = s->radius;
    path->z = s->z;
  } else {
    path->shape = NM_PATH_ELLIPSE;
    memcpy(path->centre, s->centre, sizeof path->centre);
    ellipse_axes(s->axes, s->heading, s->tilt, path->u, path->v);
  }
  return 1;
}

/* PathSpec.defining: "parameter = repr(value), ..." of the FMU parameters of the shape's fields. */
static void defining(nm_text *t, const nm_path_spec *s) {
  if (strcmp(s->shape, "polyline") == 0 || strcmp(s->shape, "waypoints") == 0) {
    nm_text_put(t, "path_file = ");
    nm_text_str(t, s->file);
    if (s->shape[0] == 'p') {
      nm_text_put(t, ", corner_radius = ");
      nm_text_float(t, s->corner_radius);
    }
    return;
  }
  if (strcmp(s->shape, "circle") == 0) {
    nm_text_put(t, "path_radius = ");
    nm_text_float(t, s->radius);
    nm_text_put(t, ", path_z = ");
    nm_text_float(t, s->z);
  } else {
    static const char *const names[8] = {"ellipse_x", "ellipse_y", "ellipse_z", "ellipse_a", "ellipse_b",
                                         "ellipse_heading", "ellipse_tilt", NULL};
    const double values[7] = {s->centre[0], s->centre[1], s->centre[2], s->axes[0], s->axes[1], s->heading,
                              s->tilt};
    for (int i = 0; names[i]; ++i) {
      nm_text_printf(t, "%s%s = ", i ? ", " : "", names[i]);
      nm_text_float(t, values[i]);
    }
  }
  nm_text_put(t, ", alpha_f = ");
  nm_text_float(t, s->alpha_f);
}

/* configured_posture_table over reach.posture_table; the failing point's message is
 * reach.reach_failure's: xi from np.linspace(0, 1, points) (i * step, the last exactly 1), the
 * point as np.round(target, 9) (rint(x * 1e9) / 1e9, numpy's order), then either the point's
 * distance from the tool's base (shown out of reach) or the starts and the closest distance. */
int nm_config_posture(const nm_path_spec *s, const nm_path *path, int points, double *table, nm_text *t) {
  nm_reach why = {0, 0.0, 0, 0.0, 0.0};
  int bad = nm_posture_table(path, points, table, &why);
  if (bad < 0) return 1;
  double step = 1.0 / (double)(points - 1);
  double xi = bad == points - 1 ? 1.0 : (double)bad * step + 0.0;
  double p[3], rounded[3];
  nm_path_point(path, xi, p);
  for (int j = 0; j < 3; ++j) rounded[j] = rint(p[j] * 1e9) / 1e9;
  const char *lead = strcmp(s->shape, "circle") == 0    ? "path_radius, path_z"
                     : strcmp(s->shape, "ellipse") == 0 ? "ellipse_x, ellipse_y, ellipse_z, ellipse_a, ellipse_b"
                     : strcmp(s->shape, "polyline") == 0 ? "path_file, corner_radius"
                                                         : "path_file";   /* shape_parameters(shape, 2) */
  nm_text_put(t, lead);
  nm_text_put(t, ": expected a path inside the workspace (every point reachable within the motor bounds), got ");
  defining(t, s);
  nm_text_printf(t, ": P_d(xi = %.6g) = ", xi);
  nm_text_floats(t, rounded, 3, "[", "]");
  if (why.beyond_tool)
    nm_text_printf(t, " m is out of reach: it is %.4g m from the tool's base, farther than the tool is long (%.4g m)",
                   why.distance_m, why.tool_length_m);
  else
    nm_text_printf(t, " m: no posture found within the motor bounds after %d starts; the closest came within %.3g m",
                   why.starts, why.closest_m);
  return 0;
}
