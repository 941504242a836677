<!--
  wmm.xml: the wheeled mobile manipulator (WMM) of wmmd, the one robot description.

  A differential-drive base (two driven front wheels, two passive rear casters) carrying a
  SCHUNK LWA4P 6-DOF arm. MuJoCo simulates it (the "truth", with perturbations applied by the
  driver after loading, never here); Pinocchio builds the controller's nominal model from the
  same file (pinocchio.buildModelFromMJCF). Keep to features both parsers handle: explicit
  <inertial> on every body, quat/pos placements, hinge and free joints, no <default> classes,
  no equality constraints, no keyframes.

  Units SI: m, kg, rad, s, N·m. Public figures (shared/notes/lwa4-canopen.md): kinematic
  layout, upper arm 0.350 m, forearm 0.305 m, position/velocity/effort limits, link masses.
  Everything else is ASSUMED and stated here:

  Base (body "base", free joint):
    frame origin  midpoint of the drive-wheel axle, x forward, y left, z up; at rest it sits
                  at z = 0.10 (the wheel radius)
    box           0.60 (x) x 0.40 (y) x 0.25 (z) m, centred at (-0.20, 0, 0.075):
                  from 0.10 in front of the axle to 0.50 behind it, bottom 0.05 above ground
    mass          50 kg, uniform solid box (includes casters, batteries, electronics)
  Drive wheels (hinges wheel_l, wheel_r, axis +y: positive rotation rolls forward):
    radius        0.10 m; width 0.04 m; track 0.50 m (wheel centres at y = +-0.25)
    mass          2 kg each, uniform solid cylinder
    armature      0.02 kg·m² (reflected motor and gear inertia, assumed)
    effort limit  20 N·m (≈ 200 N traction each, about the friction limit of the load on it)
    velocity      10 rad/s in the default configuration (1.0 m/s base speed)
    friction      1.0 sliding (MuJoCo default); the only geoms that touch the floor
  Rear casters: two frictionless spheres (condim 1, priority 1 so that their frictionless
    contact wins over the floor's), radius 0.05 m, at x = -0.45, y = +-0.15,
    part of the base body (their mass is in the base's 50 kg).
  Arm mount: the arm's mounting flange (body "arm_base") on the top of the box at
    (-0.05, 0, 0.20) in the base frame, i.e. 0.30 m above the ground. arm_base is the fixed
    J1 housing plus adapter: a solid cylinder r 0.07 m, 0.155 m high, 1.5 kg (assumed).
  Arm (LWA4P layout, zero pose: arm straight up):
    J1 yaw (z) and J2 pitch (y) intersect at the shoulder, 0.205 m above the mount flange
                  (the public figure with the base adapter; 0.11 m without it)
    J3 pitch (y, parallel to J2) and J4 roll (z, the forearm axis) at the elbow, 0.350 m
                  above the shoulder (upper arm)
    J5 pitch (y) and J6 roll (z) at the wrist, 0.305 m beyond the elbow (forearm); the
                  public 0.005 m lateral forearm offset is left out
    flange        site "flange", 0.100 m beyond the wrist centre along J6 (assumed: the
                  public files do not give it); no tool beyond the flange (tool offset 0);
                  reach from the shoulder 0.755 m
    payload       body "payload" at the flange, mass 0 here; the driver's perturbation sets
                  it (a point mass at the flange)
    link masses   0.294, 1.683, 2.1, 1.683, 0.807, 0.819 kg (public; they sum to 7.386 kg,
                  the public "about 12 kg" arm weight is not matched)
    inertias      uniform solid cylinders along each link's z axis (r, length, centre z):
                  link 1: 0.07, 0.10, 0 (shoulder, centred on the J1/J2 point)
                  link 2: 0.05, 0.35, 0.175 (upper arm)
                  link 3: 0.06, 0.12, 0.06 (elbow module)
                  link 4: 0.045, 0.185, 0.2125 (forearm tube, 0.12 to 0.305)
                  link 5: 0.05, 0.06, 0.03 (wrist module)
                  link 6: 0.045, 0.04, 0.08 (wrist roll up to the flange)
    armature      reflected rotor inertia, assumed (no public figure): 0.3, 0.3, 0.15, 0.15,
                  0.03, 0.03 kg·m² for J1…J6. Without it the wrist (J6: 0.8 g·m²) is too light
                  for any stiff servo at a 1 ms step, unlike the geared Powerball modules.
    position      +-(2.967 - 0.02) rad for J1, J2, J4, J5, J6; +-(2.714 - 0.02) for J3
    effort        370, 370, 176, 176, 41.6, 20.1 N·m (<motor> ctrlrange, gear 1; repeated as
                  the joints' actuatorfrcrange, which is where Pinocchio reads effort limits)
    damping, friction: zero here; the driver's perturbations add them to the "truth"
    The arm does not collide (contype 0): no self-collision, no contact with base or floor.
  Sensors: jointpos, jointvel and jointactuatorfrc per actuated joint, named
    <joint>_pos, <joint>_vel, <joint>_frc.
  Physics: 1 ms step, implicitfast integrator, elliptic friction cones.
-->
<mujoco model="wmm">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>

  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.80 0.80 0.80" rgb2="0.65 0.65 0.65"
             width="512" height="512"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="body" rgba="0.30 0.33 0.38 1"/>
    <material name="wheel" rgba="0.10 0.10 0.10 1"/>
    <material name="arm" rgba="0.75 0.75 0.78 1"/>
    <material name="joint" rgba="0.15 0.35 0.70 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="1.4 -1.6 1.1" xyaxes="0.7526 0.6585 0 -0.3 0.343 0.89"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor"/>

    <body name="base" pos="0 0 0.10">
      <freejoint name="base"/>
      <inertial pos="-0.20 0 0.075" mass="50" diaginertia="0.927083 1.760417 2.166667"/>
      <geom name="base_box" type="box" pos="-0.20 0 0.075" size="0.30 0.20 0.125"
            material="body" contype="0" conaffinity="0"/>
      <geom name="caster_l" type="sphere" pos="-0.45 0.15 -0.05" size="0.05"
            condim="1" priority="1" friction="0 0 0" material="wheel"/>
      <geom name="caster_r" type="sphere" pos="-0.45 -0.15 -0.05" size="0.05"
            condim="1" priority="1" friction="0 0 0" material="wheel"/>

      <body name="wheel_l_link" pos="0 0.25 0">
        <joint name="wheel_l" type="hinge" axis="0 1 0" actuatorfrcrange="-20 20" armature="0.02"/>
        <inertial pos="0 0 0" mass="2" diaginertia="0.0052667 0.01 0.0052667"/>
        <geom name="wheel_l_geom" type="cylinder" size="0.10 0.02"
              quat="0.70710678 0.70710678 0 0" material="wheel"/>
      </body>
      <body name="wheel_r_link" pos="0 -0.25 0">
        <joint name="wheel_r" type="hinge" axis="0 1 0" actuatorfrcrange="-20 20" armature="0.02"/>
        <inertial pos="0 0 0" mass="2" diaginertia="0.0052667 0.01 0.0052667"/>
        <geom name="wheel_r_geom" type="cylinder" size="0.10 0.02"
              quat="0.70710678 0.70710678 0 0" material="wheel"/>
      </body>

      <body name="arm_base" pos="-0.05 0 0.20">
        <inertial pos="0 0 0.0775" mass="1.5" diaginertia="0.00484063 0.00484063 0.003675"/>
        <geom name="arm_base_geom" type="cylinder" pos="0 0 0.0775" size="0.07 0.0775"
              material="arm" contype="0" conaffinity="0"/>

        <body name="arm_link_1" pos="0 0 0.205">
          <joint name="arm_1" type="hinge" axis="0 0 1" range="-2.947 2.947"
                 actuatorfrcrange="-370 370" armature="0.3"/>
          <inertial pos="0 0 0" mass="0.294" diaginertia="0.00060515 0.00060515 0.0007203"/>
          <geom name="arm_link_1_geom" type="cylinder" size="0.07 0.05" material="joint"
                contype="0" conaffinity="0"/>

          <body name="arm_link_2" pos="0 0 0">
            <joint name="arm_2" type="hinge" axis="0 1 0" range="-2.947 2.947"
                   actuatorfrcrange="-370 370" armature="0.3"/>
            <inertial pos="0 0 0.175" mass="1.683"
                      diaginertia="0.0182325 0.0182325 0.00210375"/>
            <geom name="arm_link_2_geom" type="cylinder" pos="0 0 0.175" size="0.05 0.175"
                  material="arm" contype="0" conaffinity="0"/>

            <body name="arm_link_3" pos="0 0 0.350">
              <joint name="arm_3" type="hinge" axis="0 1 0" range="-2.694 2.694"
                     actuatorfrcrange="-176 176" armature="0.15"/>
              <inertial pos="0 0 0.06" mass="2.1" diaginertia="0.00441 0.00441 0.00378"/>
              <geom name="arm_link_3_geom" type="cylinder" pos="0 0 0.06" size="0.06 0.06"
                    material="joint" contype="0" conaffinity="0"/>

              <body name="arm_link_4" pos="0 0 0">
                <joint name="arm_4" type="hinge" axis="0 0 1" range="-2.947 2.947"
                       actuatorfrcrange="-176 176" armature="0.15"/>
                <inertial pos="0 0 0.2125" mass="1.683"
                          diaginertia="0.00565208 0.00565208 0.00170404"/>
                <geom name="arm_link_4_geom" type="cylinder" pos="0 0 0.2125"
                      size="0.045 0.0925" material="arm" contype="0" conaffinity="0"/>

                <body name="arm_link_5" pos="0 0 0.305">
                  <joint name="arm_5" type="hinge" axis="0 1 0" range="-2.947 2.947"
                         actuatorfrcrange="-41.6 41.6" armature="0.03"/>
                  <inertial pos="0 0 0.03" mass="0.807"
                            diaginertia="0.000746475 0.000746475 0.00100875"/>
                  <geom name="arm_link_5_geom" type="cylinder" pos="0 0 0.03"
                        size="0.05 0.03" material="joint" contype="0" conaffinity="0"/>

                  <body name="arm_link_6" pos="0 0 0">
                    <joint name="arm_6" type="hinge" axis="0 0 1" range="-2.947 2.947"
                           actuatorfrcrange="-20.1 20.1" armature="0.03"/>
                    <inertial pos="0 0 0.08" mass="0.819"
                              diaginertia="0.000523819 0.000523819 0.000829237"/>
                    <geom name="arm_link_6_geom" type="cylinder" pos="0 0 0.08"
                          size="0.045 0.02" material="arm" contype="0" conaffinity="0"/>
                    <site name="flange" pos="0 0 0.10" size="0.01"/>

                    <body name="payload" pos="0 0 0.10">
                      <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="wheel_l" joint="wheel_l" gear="1" ctrlrange="-20 20"/>
    <motor name="wheel_r" joint="wheel_r" gear="1" ctrlrange="-20 20"/>
    <motor name="arm_1" joint="arm_1" gear="1" ctrlrange="-370 370"/>
    <motor name="arm_2" joint="arm_2" gear="1" ctrlrange="-370 370"/>
    <motor name="arm_3" joint="arm_3" gear="1" ctrlrange="-176 176"/>
    <motor name="arm_4" joint="arm_4" gear="1" ctrlrange="-176 176"/>
    <motor name="arm_5" joint="arm_5" gear="1" ctrlrange="-41.6 41.6"/>
    <motor name="arm_6" joint="arm_6" gear="1" ctrlrange="-20.1 20.1"/>
  </actuator>

  <sensor>
    <jointpos name="wheel_l_pos" joint="wheel_l"/>
    <jointpos name="wheel_r_pos" joint="wheel_r"/>
    <jointpos name="arm_1_pos" joint="arm_1"/>
    <jointpos name="arm_2_pos" joint="arm_2"/>
    <jointpos name="arm_3_pos" joint="arm_3"/>
    <jointpos name="arm_4_pos" joint="arm_4"/>
    <jointpos name="arm_5_pos" joint="arm_5"/>
    <jointpos name="arm_6_pos" joint="arm_6"/>
    <jointvel name="wheel_l_vel" joint="wheel_l"/>
    <jointvel name="wheel_r_vel" joint="wheel_r"/>
    <jointvel name="arm_1_vel" joint="arm_1"/>
    <jointvel name="arm_2_vel" joint="arm_2"/>
    <jointvel name="arm_3_vel" joint="arm_3"/>
    <jointvel name="arm_4_vel" joint="arm_4"/>
    <jointvel name="arm_5_vel" joint="arm_5"/>
    <jointvel name="arm_6_vel" joint="arm_6"/>
    <jointactuatorfrc name="wheel_l_frc" joint="wheel_l"/>
    <jointactuatorfrc name="wheel_r_frc" joint="wheel_r"/>
    <jointactuatorfrc name="arm_1_frc" joint="arm_1"/>
    <jointactuatorfrc name="arm_2_frc" joint="arm_2"/>
    <jointactuatorfrc name="arm_3_frc" joint="arm_3"/>
    <jointactuatorfrc name="arm_4_frc" joint="arm_4"/>
    <jointactuatorfrc name="arm_5_frc" joint="arm_5"/>
    <jointactuatorfrc name="arm_6_frc" joint="arm_6"/>
  </sensor>
</mujoco>
