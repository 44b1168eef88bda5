/* Test stand-in for nm_path_point (nm_path.c), for linking nm_kinematics.c alone: the path is a
 * table of points given by the test, path->knots[i] -> path->coef[3 i .. 3 i + 2], looked up by the
 * exact xi (an xi not in the table gives NaN, so a grid unlike numpy's linspace fails the test). */
#include <math.h>

#include "nm_types.h"

void nm_path_point(const nm_path *path, double xi, double p[3]) {
  int i, k;
  for (i = 0; i < path->segments; ++i)
    if (path->knots[i] == xi) {
      for (k = 0; k < 3; ++k) p[k] = path->coef[3 * i + k];
      return;
    }
  for (k = 0; k < 3; ++k) p[k] = NAN;
}
