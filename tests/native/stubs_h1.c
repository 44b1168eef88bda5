/* Test stand-in for nm_tip_position (nm_kinematics.c), so that nm_supervisor.c links alone: a
 * straight port of plant_models.kinematics.tip_position (joint_angles, _rot, _matmul,
 * _chain_from_joints), its constants as plant_models.params gives them (repr). */
#include <math.h>

#include "nm_types.h"

static const double ROLL_REDUCTION = 20.0, KAPPA_E1 = 0.00909090909090909, KAPPA_E2 = 0.010638297872340424,
                    KAPPA_W = 0.007751032923662785, KAPPA_J = 0.007751032923662785, ELBOW_COUPLING = 0.5,
                    ELBOW_LINK_M = 0.00975, WRIST_LINK_M = 0.005, JAW_LENGTH_M = 0.012;

static void rot(char axis, double angle, double m[3][3])
{
  double c = cos(angle), s = sin(angle), z = 0.0 * c, o = 0.0 * c + 1.0;
  double x[3][3] = {{o, z, z}, {z, c, -s}, {z, s, c}};
  double y[3][3] = {{c, z, s}, {z, o, z}, {-s, z, c}};
  double w[3][3] = {{c, -s, z}, {s, c, z}, {z, z, o}};
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) m[i][j] = axis == 'x' ? x[i][j] : axis == 'y' ? y[i][j] : w[i][j];
}

void nm_tip_position(const double theta[NM], double p[3])
{
  double q[8];
  q[0] = theta[0] / ROLL_REDUCTION;
  q[1] = 2.0 * asin(KAPPA_E1 * theta[1]);
  q[2] = 2.0 * asin(ELBOW_COUPLING * KAPPA_E1 * theta[1]);
  q[3] = 2.0 * asin(KAPPA_E2 * theta[2]);
  q[4] = 2.0 * asin(ELBOW_COUPLING * KAPPA_E2 * theta[2]);
  q[5] = 2.0 * asin(KAPPA_W * theta[3]);
  q[6] = q[7] = 2.0 * asin(KAPPA_J * theta[4]);
  double chain_q[7] = {q[0], q[1], q[2], q[3], q[4], q[5], (q[6] + q[7]) / 2.0};
  static const char axes[7] = {'z', 'y', 'y', 'x', 'x', 'y', 'x'};
  double links[7] = {0.0, ELBOW_LINK_M, ELBOW_LINK_M, ELBOW_LINK_M, ELBOW_LINK_M, WRIST_LINK_M, JAW_LENGTH_M};
  double r[3][3] = {{1.0, 0.0, 0.0}, {0.0, 1.0, 0.0}, {0.0, 0.0, 1.0}}, pos[3] = {0.0, 0.0, 0.0};
  for (int k = 0; k < 7; k++) {
    double b[3][3], out[3][3];
    rot(axes[k], chain_q[k], b);
    for (int i = 0; i < 3; i++)
      for (int j = 0; j < 3; j++) out[i][j] = r[i][0] * b[0][j] + r[i][1] * b[1][j] + r[i][2] * b[2][j];
    for (int i = 0; i < 3; i++)
      for (int j = 0; j < 3; j++) r[i][j] = out[i][j];
    for (int i = 0; i < 3; i++) pos[i] = pos[i] + r[i][2] * links[k];
  }
  for (int i = 0; i < 3; i++) p[i] = pos[i];
}
