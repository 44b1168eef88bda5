/* The paths made of a waypoint file (path_shape "polyline" and "waypoints"), private to
 * nm_path_file.c (plant_models/paths/waypoint_file.py and spec.build_path's file branch) and
 * nm_path_spline.c (paths/spline.py and paths/polyline.py). The result is an nm_path of shape
 * NM_PATH_PIECEWISE in nm_path.c's layout: knots[segments + 1], coef[12 * segments].
 *
 * Messages are Python's str(exc) of the PathFileError or PathError, written into a fixed
 * buffer here (not nm_config_text.c, so that the path modules link without the configuration). */
#ifndef NM_PATH_BUILD_H
#define NM_PATH_BUILD_H

#include <stddef.h>

#include "nm_types.h"

/* A message being written into (buf, cap): always terminated, cut when long. */
typedef struct {
  char *buf;
  size_t len, cap;
} nm_msg;

void nm_msg_init(nm_msg *m, char *buf, size_t cap);
void nm_msg_put(nm_msg *m, const char *s);
void nm_msg_printf(nm_msg *m, const char *fmt, ...)
#if defined(__GNUC__)  /* gnu_printf: the C99 formats (%zu), also on mingw (__USE_MINGW_ANSI_STDIO) */
    __attribute__((format(gnu_printf, 2, 3)))
#endif
    ;
void nm_msg_float(nm_msg *m, double x);          /* repr(float(x)) */
void nm_msg_str(nm_msg *m, const char *s);       /* repr(str) */

/* waypoint_file.Waypoints: points (n, 3), times (n,) or NULL, each point's row; owned. */
typedef struct {
  int n;
  double *points, *times;
  int *rows;
} nm_waypoints;

/* waypoint_file.read_waypoints(file); 0 and the PathFileError's text on failure. */
int nm_read_waypoints(const char *file, nm_waypoints *wp, char *err, size_t err_len);
void nm_waypoints_free(nm_waypoints *wp);
int nm_waypoints_closed(const nm_waypoints *wp);  /* Waypoints.closed */

/* spec.build_path for path_shape "polyline" (polyline = 1) or "waypoints" (0) from the CSV
 * file: 0 on failure with str(exc) in err and *corner_field 1 when the error's field is
 * path_corner_radius_m (rounded_polyline's), 0 when it is path_file. */
int nm_path_build_file(const char *file, int polyline, double corner_radius_m, nm_path *path, char *err,
                       size_t err_len, int *corner_field);

/* spline.spline_coefficients: coef (k, 4, 3) of the spline through y (k + 1, 3) at u (k + 1);
 * 0 if out of memory. */
int nm_spline_coefficients(int k, const double *u, const double *y, int periodic, double *coef);
/* spline.arc_length_spline and spline.timed_spline over n points: *segments, *knots and *coef
 * allocated (the caller frees); 0 if out of memory. */
int nm_arc_length_spline(int n, const double *points, int closed, int *segments, double **knots, double **coef);
int nm_timed_spline(int n, const double *times, const double *points, int closed, int *segments, double **knots,
                    double **coef);
/* polyline.rounded_polyline: as above; 0 with the PathError's text when it does not round
 * (*err_len 0 and 0: out of memory). rows: each vertex's line, source: the file name. */
int nm_rounded_polyline(int n, const double *vertices, double corner_radius_m, int closed, const int *rows,
                        const char *source, int *segments, double **knots, double **coef, char *err,
                        size_t err_len);

/* numpy's 1-D np.linalg.norm(x) and x @ y of 3-vectors: OpenBLAS ddot, a fused chain from
 * the first product (measured against numpy on this library's builds). */
double nm_dot3(const double a[3], const double b[3]);
double nm_norm3(const double a[3]);

#endif
