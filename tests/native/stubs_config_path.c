/* Test-only stand-ins for nm_path.c and nm_kinematics.c, linked by test_config.py only when those
 * modules do not compile: the path's point (trig.circle_parts / ellipse_parts) and a posture
 * table that fails where the test expects it to (radius or first semi-axis above 0.03 m, at
 * the point 37, residual a tenth of that radius), so the message's wording can still be checked. */
#include <math.h>
#include <stdlib.h>

#include "nm_types.h"

void nm_path_point(const nm_path *path, double xi, double p[3]) {
  double a = path->alpha_f * xi, c = cos(a), s = sin(a);
  if (path->shape == NM_PATH_CIRCLE) {
    p[0] = path->radius * c;
    p[1] = path->radius * s;
    p[2] = path->z;
  } else {
    for (int i = 0; i < 3; ++i) p[i] = path->centre[i] + path->u[i] * c + path->v[i] * s;
  }
}

void nm_path_free(nm_path *path) {
  free(path->knots);
  free(path->coef);
  path->knots = path->coef = NULL;
}

int nm_posture_table(const nm_path *path, int points, double *table, double *residual_m) {
  double size = path->shape == NM_PATH_CIRCLE ? path->radius : sqrt(path->u[0] * path->u[0] + path->u[1] * path->u[1]);
  for (int i = 0; i < points * NM; ++i) table[i] = 1e-3 * i;
  if (size > 0.03) {
    *residual_m = size / 10.0;
    return 37 < points ? 37 : points - 1;
  }
  return -1;
}
