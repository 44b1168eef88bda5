"""Desired tip paths as data: the paper's circle, an ellipse, a rounded polyline and a spline through
waypoints, each P_d(xi) with dP_d/dxi over xi in [0, 1] in numpy and casadi alike.

- :mod:`~plant_models.paths.base`: what every path offers (:class:`~plant_models.paths.base.TipPath`);
- :mod:`~plant_models.paths.trig`: the circle of eq. (4) and the ellipse;
- :mod:`~plant_models.paths.piecewise`, :mod:`~plant_models.paths.spline`,
  :mod:`~plant_models.paths.polyline`, :mod:`~plant_models.paths.waypoint_file`: paths from points;
- :mod:`~plant_models.paths.spec`: the parameters of a path, their FMU names, the build;
- :mod:`~plant_models.paths.reach`: the posture table along a path and the start posture.

The path lives with the robot's kinematics, below the controller, because the system loader
(which imports no controller) computes the start posture of a plant from the controller's path.
"""
