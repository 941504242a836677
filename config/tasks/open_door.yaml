# The open-door task of the paper (fnn-ekf-wmm.md, Sect. 5.2 and Table 1), planned by
# wmmd/plan/open_door.py; the reading and the pipeline are in docs/open_door.md.
#
# Conventions (the reading taken, ../shared/paper/READING.md):
# - Units: the paper's. Lengths in mm, angles in degrees; the planner converts them to m and
#   rad once, when it loads this file.
# - p_x, p_y, p_z, p_o, p_a, p_t: the pose of the tool frame in the arm-base frame, i.e. the
#   arm's mounting flange on the platform (body arm_base of sim/models/wmm.xml: x forward,
#   y left, z up, 0.30 m above the floor). So the arm stands still from point 3 to point 5
#   while the platform drives.
# - p_o, p_a, p_t are the orientation / approach / tool angles, read as intrinsic Z-Y-Z Euler
#   angles: R = Rz(p_o) · Ry(p_a) · Rz(p_t). This is the Euler set of Paul's robot texts and of
#   the O-A-T angles of the VAL controllers: p_o turns about the arm-base z, p_a tilts the
#   approach axis (the tool's z) away from the base z, p_t turns the tool about its own
#   approach axis, last, which is what the name "tool angle" says. With it, the approach axis of
#   point 1 points 29° off straight down, outward to the right (toward the door on the
#   platform's right, where the tool is, y ≈ -537 mm), and every point is reached by one smooth
#   arm configuration (elbow up, wrist below). scipy's sequence string "ZYZ" (upper case:
#   intrinsic); "xyz"-like lower case strings are extrinsic.
# - x_b, y_b, θ_B: the platform pose in the odometry frame whose origin is the platform's pose
#   at point 1 (where it stands when the task starts), x forward, y left. θ_B is positive
#   CLOCKWISE seen from above: points 1→2 then turn 45° to the right in place, 2→5 drive
#   straight ahead 424 mm along (+x, -y), 5→6 and 6→7 turn back left 45° each. (Read
#   counter-clockwise, 2→3 would be a sideways move, which the planner refuses.)
# - The tool is the flange itself (tool offset 0): the robot description has no tool beyond
#   the flange, which is 0.100 m beyond the wrist centre.
# - Timing is this project's (the paper gives none): segment durations below, chosen so that
#   the base moves at a walking pace and every joint stays well inside its limits
#   (config/wmmd.yaml: arm 1.26 rad/s, 2 rad/s², 10 rad/s³; wheels 10 rad/s, 5 rad/s², 20 rad/s³).

task: open_door
source: "fnn-ekf-wmm.md, Sect. 5.2, Table 1 (trajectory control points of mobile manipulator)"

conventions:
  length_unit: mm
  angle_unit: deg
  frame: arm_base
  euler: ZYZ                  # R = Rz(p_o)·Ry(p_a)·Rz(p_t), intrinsic
  theta_b_positive: clockwise

tool:
  offset_mm: [0.0, 0.0, 0.0]  # tool origin in the flange frame
  euler_deg: [0.0, 0.0, 0.0]  # tool orientation in the flange frame (same sequence)

points:   # Table 1, one column per point
  1: {p_x: 12.49, p_y: -536.72, p_z: 324.80, p_o: 280.40, p_a: 151.16, p_t: 13.90,
      x_b: 0.00, y_b: 0.00, theta_b: 0.00}
  2: {p_x: 31.20, p_y: -536.39, p_z: 287.45, p_o: 284.50, p_a: 155.01, p_t: 16.25,
      x_b: 0.00, y_b: 0.00, theta_b: 45.00}
  3: {p_x: 49.90, p_y: -533.58, p_z: 259.47, p_o: 288.58, p_a: 157.87, p_t: 18.52,
      x_b: 100.00, y_b: -100.00, theta_b: 45.00}
  4: {p_x: 49.90, p_y: -533.58, p_z: 259.47, p_o: 288.58, p_a: 157.87, p_t: 18.52,
      x_b: 200.00, y_b: -200.00, theta_b: 45.00}
  5: {p_x: 49.90, p_y: -533.58, p_z: 259.47, p_o: 288.58, p_a: 157.87, p_t: 18.52,
      x_b: 300.00, y_b: -300.00, theta_b: 45.00}
  6: {p_x: 52.95, p_y: -533.58, p_z: 233.53, p_o: 316.94, p_a: 149.67, p_t: 46.74,
      x_b: 300.00, y_b: -300.00, theta_b: 0.00}
  7: {p_x: 63.30, p_y: -533.58, p_z: 209.41, p_o: 331.59, p_a: 137.63, p_t: 61.25,
      x_b: 300.00, y_b: -300.00, theta_b: -45.00}

timing:
  # Duration of each segment, point k to k+1, s. Each run of one kind of motion (arm 1→3 and
  # 5→7; platform turn 1→2, drive 2→5, turn 5→7) starts and ends at rest and passes its
  # inner points at these times.
  segments_s: [3.0, 3.0, 2.0, 3.0, 3.0, 3.0]
  ik_sample_s: 0.1            # IK samples of the tool path at most this far apart (and at
                              # least 16 per segment)
  degree: 7                   # septic B-splines: velocity, acceleration, jerk 0 at rest

ik:
  seed_deg: [-90.0, 35.0, 70.0, 0.0, 45.0, 0.0]   # guess for point 1: elbow up, wrist below
  joint_margin_deg: 1.0                            # kept off every joint limit
  position_tolerance_mm: 0.001
  orientation_tolerance_deg: 0.001
  max_joint_step_deg: 10.0                         # between consecutive IK samples
  max_iterations: 300
  damping: 0.001
