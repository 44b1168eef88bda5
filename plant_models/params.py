"""The Micro-IGES robot description: every geometric and drive number in one place.

The paper (section II and IV) fixes only a few numbers: a 27 cm rigid shaft, a 39 mm flexible
section at home, the 1:2 gear coupling of each elbow's two joints, motor position bounds of
±[280, 55, 47, 74, 74] rad, a ±4.3 mNm motor torque limit, and a circular path of 15 mm radius at
z = 51.4 mm that the tool tracks. Every other number here is our choice; the line beside it says
why. The constraint on the choice: the path of eq. (4) lies inside the reachable workspace with
margin and inside the motor bounds, and the motors need more than one full turn to reach the joint
limits ("due to the routing of the tendons around the capstan").

Frames and units: SI (m, rad) inside. The base frame sits at the proximal end of the flexible
section, z along the shaft axis pointing distally; the roll turns everything about z.
"""

from __future__ import annotations

import math

# --- Motors -------------------------------------------------------------------------------------
#: The five controlled motors, in the paper's order theta = [R, e1, e2, W, j1].
MOTOR_NAMES: tuple[str, ...] = ("R", "e1", "e2", "W", "j1")
#: The six torque-carrying motors: the five above plus the second jaw motor, which the drive
#: moves equally with j1 at null grip (the paper's Gamma_d has six components).
TORQUE_NAMES: tuple[str, ...] = MOTOR_NAMES + ("j2",)
N_MOTORS = len(MOTOR_NAMES)
N_TORQUES = len(TORQUE_NAMES)

#: Motor position bounds, rad (paper, section IV-B).
THETA_MAX_RAD: tuple[float, ...] = (280.0, 55.0, 47.0, 74.0, 74.0)
#: Motor torque limit, N·m (paper: ±4.3 mNm); the same for all six motors.
TAU_MOTOR_MAX_NM = 4.3e-3
TAU_MOTOR_MAX_MNM = 4.3

# --- Joints -------------------------------------------------------------------------------------
#: The eight joints in chain order: roll, elbow 1 (two coupled pitch joints a, b), elbow 2 (two
#: coupled yaw joints a, b), wrist pitch, and the two jaws (their mean is the wrist yaw).
JOINT_NAMES: tuple[str, ...] = ("R", "e1a", "e1b", "e2a", "e2b", "W", "j1", "j2")
N_JOINTS = len(JOINT_NAMES)

#: Roll: the shaft is driven through a 20:1 reduction. 280 rad of motor give ±14 rad (±2.2 turns)
#: of shaft roll, so two loops of the path (4π = 12.6 rad) fit if the roll alone made the circle.
ROLL_REDUCTION = 20.0

#: Bending joints are notched flexures: a tendon at offset d from the neutral axis shortens by
#: 2·d·sin(q/2) when the joint bends by q, while the capstan pays out r_c·theta/G. Hence
#: q = 2·asin(kappa·theta) with kappa = r_c / (2·d·G): the nonlinear motor→joint map l(theta).
#: kappa is chosen so that the motor bound reaches the joint limit below (sin(q_max/2) =
#: kappa·theta_max), i.e. 8.8 (e1), 7.5 (e2) and 11.8 (W, jaws) motor turns end to end, "more
#: than one full turn". The second joint of each elbow is driven through the 1:2 gear coupling:
#: its capstan turns half as far, so its tendon travel is half as long.
JOINT_LIMIT_ELBOW_RAD = math.radians(60.0)  # proximal elbow joints; notched-flexure range
JOINT_LIMIT_WRIST_RAD = math.radians(70.0)  # wrist pitch and jaws: wider single-joint range
ELBOW_COUPLING = 0.5  # capstan b turns half of capstan a (the 1:2 gear pair)
KAPPA_E1 = math.sin(JOINT_LIMIT_ELBOW_RAD / 2) / THETA_MAX_RAD[1]
KAPPA_E2 = math.sin(JOINT_LIMIT_ELBOW_RAD / 2) / THETA_MAX_RAD[2]
KAPPA_W = math.sin(JOINT_LIMIT_WRIST_RAD / 2) / THETA_MAX_RAD[3]
KAPPA_J = math.sin(JOINT_LIMIT_WRIST_RAD / 2) / THETA_MAX_RAD[4]

# --- Geometry -----------------------------------------------------------------------------------
SHAFT_LENGTH_M = 0.27  # paper; proximal to the base frame, so it does not enter P(theta)
FLEX_LENGTH_M = 0.039  # paper: flexible section at home
#: The four elbow joints share the flexible section evenly: e1a at its start, then e1b, e2a and
#: e2b a quarter further each; the wrist pitch sits at its distal end.
ELBOW_LINK_M = FLEX_LENGTH_M / 4
#: Wrist link (wrist pitch to jaw pivot) and jaw length (pivot to tip): together 17 mm, so the
#: tip sits at 56 mm at home and the path's points (53.5 mm from the base) need a moderate bend,
#: not a stretched-out chain.
WRIST_LINK_M = 0.005
JAW_LENGTH_M = 0.012
HOME_TIP_Z_M = FLEX_LENGTH_M + WRIST_LINK_M + JAW_LENGTH_M

# --- The paper's path (eq. 4) -------------------------------------------------------------------
PATH_RADIUS_M = 0.015
PATH_Z_M = 0.0514
PATH_ALPHA_F_RAD = 4.0 * math.pi  # two loops

#: Communication step of every FMU in this project (paper: 10 ms sampling time).
STEP_S = 0.01
