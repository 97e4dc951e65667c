# The 6R arm of Markova, Biryukova, Shidlovsky, "Modeling the robotic complex control system".
# This file is the one source of truth for the arm: FK, the URDF, the env's limits, IK and the
# microcontroller's clamps are all read from it. SI units: metres, radians, seconds.
name: paper6r
convention: modified          # Craig: T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)

# Joint limits: the paper gives none. These are chosen for this geometry (PUMA-like, frame 0 at
# the shoulder, upper arm a2 = 312 mm along x at theta2 = 0, forearm d4 = 230 mm hanging along -z
# at theta3 = 0):
#  - j1 +-170 deg: a base turntable with a cable loop, not continuous.
#  - j2 -135..+60 deg: negative theta2 raises the upper arm (p_z = -a2 s2); beyond +60 deg it
#    would swing into the pedestal below the shoulder.
#  - j3 -190..+65 deg: theta3 = +90 deg folds the forearm back onto the upper arm, so the upper
#    limit stops short of that; theta3 = -90 deg is the fully stretched arm.
#  - j4 +-175 deg, j6 +-180 deg: wrist roll joints limited only by their cables.
#  - j5 +-120 deg: wrist pitch, stopped before the tool hits the forearm.
# Velocities: shoulder and elbow 1.5 rad/s, wrist 2.0-2.5 rad/s; efforts (N m, peak, for the
# URDF) sized for the 0.54 m reach and a 1 kg payload.
joints:
  - {name: j1, alpha: 0.0,                 a: 0.0,   d: 0.0,   theta_offset: 0.0, lower: -2.9670597, upper: 2.9670597, velocity: 1.5, effort: 40}
  - {name: j2, alpha: -1.5707963267948966, a: 0.0,   d: 0.015, theta_offset: 0.0, lower: -2.3561945, upper: 1.0471976, velocity: 1.5, effort: 40}
  - {name: j3, alpha: 0.0,                 a: 0.312, d: 0.0,   theta_offset: 0.0, lower: -3.3161256, upper: 1.1344640, velocity: 1.5, effort: 20}
  - {name: j4, alpha: -1.5707963267948966, a: 0.0,   d: 0.230, theta_offset: 0.0, lower: -3.0543262, upper: 3.0543262, velocity: 2.0, effort: 6}
  - {name: j5, alpha: 1.5707963267948966,  a: 0.0,   d: 0.0,   theta_offset: 0.0, lower: -2.0943951, upper: 2.0943951, velocity: 2.0, effort: 6}
  - {name: j6, alpha: -1.5707963267948966, a: 0.0,   d: 0.0,   theta_offset: 0.0, lower: -3.1415927, upper: 3.1415927, velocity: 2.5, effort: 3}

# A ready pose away from the wrist singularity (theta5 = 0) and the stretched elbow.
home: [0.0, -0.5, -0.3, 0.0, -0.9, 0.0]

# Tool centre point after frame 6. The paper's tool point is the wrist centre (identity).
tool:
  xyz: [0.0, 0.0, 0.0]
  rpy: [0.0, 0.0, 0.0]

# The microcontroller's joint servo loop; the reach env steps at the same rate.
control:
  rate_hz: 20.0

gripper:
  max_opening: 0.08   # m, jaw opening at fully open
  speed: 0.1          # m/s
