# A UR5-like arm (Universal Robots UR5, CB-series) in *standard* DH: the second arm of dhlearn.
# It has no spherical wrist (wrist axes offset by d5, d6), so dhlearn's closed form does not
# apply and IK goes through the Levenberg-Marquardt solver (robot.ik); it also exercises the standard convention.
# DH table: Universal Robots' published parameters for the UR5 (m, rad):
#   a = (0, -0.425, -0.39225, 0, 0, 0), d = (0.089159, 0, 0, 0.10915, 0.09465, 0.0823),
#   alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
# Limits: the real joints turn +-360 deg; the elbow is limited to +-180 deg (as in Universal
# Robots' ROS description, the forearm cannot pass through the upper arm). Velocities: 180 deg/s
# (the UR5's maximum joint speed); efforts: 150 N m (base, shoulder, elbow) and 28 N m (wrists).
name: ur5
convention: standard          # T_i = RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i)
joints:
  - {name: shoulder_pan,  alpha: 1.5707963267948966,  a: 0.0,      d: 0.089159, lower: -6.283185307179586, upper: 6.283185307179586, velocity: 3.141592653589793, effort: 150}
  - {name: shoulder_lift, alpha: 0.0,                 a: -0.425,   d: 0.0,      lower: -6.283185307179586, upper: 6.283185307179586, velocity: 3.141592653589793, effort: 150}
  - {name: elbow,         alpha: 0.0,                 a: -0.39225, d: 0.0,      lower: -3.141592653589793, upper: 3.141592653589793, velocity: 3.141592653589793, effort: 150}
  - {name: wrist_1,       alpha: 1.5707963267948966,  a: 0.0,      d: 0.10915,  lower: -6.283185307179586, upper: 6.283185307179586, velocity: 3.141592653589793, effort: 28}
  - {name: wrist_2,       alpha: -1.5707963267948966, a: 0.0,      d: 0.09465,  lower: -6.283185307179586, upper: 6.283185307179586, velocity: 3.141592653589793, effort: 28}
  - {name: wrist_3,       alpha: 0.0,                 a: 0.0,      d: 0.0823,   lower: -6.283185307179586, upper: 6.283185307179586, velocity: 3.141592653589793, effort: 28}

# A ready pose away from the stretched-arm and wrist singularities.
home: [0.0, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0]

tool:
  xyz: [0.0, 0.0, 0.0]
  rpy: [0.0, 0.0, 0.0]

control:
  rate_hz: 20.0

gripper:
  max_opening: 0.085
  speed: 0.1
