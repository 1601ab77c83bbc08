<!--
  AgileX PiPER (6-DOF arm + parallel gripper), hand-written MJCF.

  Kinematics, joint limits, masses and centres of mass follow the newer PiPER URDF convention
  (piper_ros, link1 0.71 kg; docs/can-protocols.md, 'PiPER kinematics'). ONE file serves
  MuJoCo (simulation, mink IK) and Pinocchio (pinocchio.buildModelFromMJCF: FK, Jacobians,
  gravity).

  Frames and units: metres, radians, kilograms. The base frame is the world frame of this file
  (base_link sits at the origin, z up, x forward). Every joint rotates about +z of its child
  frame (the URDF convention); the URDF origins' rpy (fixed-axis X-Y-Z) are written here as
  quaternions (w, x, y, z) of Rz(yaw) Ry(pitch) Rx(roll), computed from the URDF's own
  rounded numbers (1.5708, -0.1359, -3.1416, -1.7939):
    joint2 rpy (1.5708, -0.1359, -3.1416) -> quat 0.04800844 -0.04801344 -0.70547610 -0.70547386
    joint3 rpy (0, 0, -1.7939)             -> quat 0.62399622 0 0 -0.78142736
    joint4 / joint6 rpy (1.5708, 0, 0)     -> quat 0.70710548 0.70710808 0 0
    joint5 rpy (-1.5708, 0, 0)             -> quat 0.70710548 -0.70710808 0 0
  Check value (tests/robot/test_piper.py): at q = 0 (the folded rest pose) the flange (site
  "flange", the link6 origin) sits at (56.142, 0, 213.193) mm with pitch 85.0 deg; the vendor's
  DH forward kinematics gives (56.128, 0, 213.266) mm.

  Modelling choices (not in the reference):
  - Inertias. The published PiPER inertias are rough (link2 looks inflated, one public finger
    inertia is negative), so every body gets the published mass and centre of mass with a
    diagonal inertia of a uniform solid of that mass, aligned with the link frame:
      base_link    box 120 x 100 x 100 mm          link1  cylinder r 45, h 70 mm (axis z)
      link2        cylinder r 30, l 300 mm (x)     link3  cylinder r 25, l 250 mm (y)
      link4        box 60 x 60 x 70 mm             link5  cylinder r 30, l 100 mm (y)
      link6        disc r 30, h 10 mm (0.007 kg as published: the flange plate)
      gripper_base box 50 x 90 x 70 mm (0.45 kg)   fingers box 20 x 8 x 45 mm (0.025 kg)
    Uniform solids satisfy the triangle inequality by construction. The finger COMs are not
    published: they sit at the pad centres.
  - Collision geometry is capsules, cylinders and boxes of the links' outer size. The finger
    pads' inner faces are the finger joint frames' y = 0 planes, so the jaw gap is twice the
    finger position (0 closed .. 70 mm at the 0.035 m range end). Closed fingers touch each
    other: that pair is excluded from contacts (below).
  - TCP. The vendor's TCP demo uses (0, 0, 0.145) m in the flange frame; that point lies
    between the pads (flange z 0.110 .. 0.157), 12 mm above the fingertips, so it is kept. The
    TCP site's x axis is the approach direction (flange z) and its y axis the finger axis
    (flange y), the WidowX/Bridge convention (vote_ctrl/sim/expert.py POINT_DOWN).
  - Position actuators: kp 200 (J1-J3) and 50 (J4-J6) N.m/rad, dampratio 1, forcerange = the
    effort of robot.toml (the vendor firmware runs a stiff joint position loop: the arm does
    not sag under gravity). That loop is modelled by gravity compensation through the
    actuators (gravcomp="1" on every moving body, actuatorgravcomp on every joint): the
    compensation counts against forcerange, as a real servo's torque would. The gripper
    actuator drives joint7; the equality constraint `finger_mirror` keeps joint8 = -joint7.
  - joint7 slides along -y of the gripper base, joint8 along +y (the URDF's axes, written as
    vectors in the gripper base frame; the finger bodies' frames are parallel to it).

  Attaching into a larger scene: as robots/widowx/wx250s.xml (MjSpec attach_body of
  "base_link" with a prefix). The child's <option> is not copied by attach: the scene must set
  integrator="implicitfast", cone="elliptic", impratio="10" (timestep 0.002 s). Default
  classes and materials are prefixed "piper". Every body has an explicit <inertial>, so geoms
  never add mass. No lights, keyframes or floor: those belong to the scene.
-->
<mujoco model="piper">
  <compiler angle="radian" autolimits="true"/>

  <option integrator="implicitfast" cone="elliptic" impratio="10"/>

  <asset>
    <material name="piper_white" rgba="0.85 0.85 0.87 1"/>
    <material name="piper_dark" rgba="0.15 0.15 0.17 1"/>
    <material name="piper_pad" rgba="0.35 0.35 0.38 1"/>
  </asset>

  <default>
    <default class="piper">
      <joint axis="0 0 1" frictionloss="0.1" armature="0.1" actuatorgravcomp="true"/>
      <geom material="piper_white" contype="1" conaffinity="1" condim="3" group="0"/>
      <site group="4" size="0.005" rgba="1 0.4 0 1"/>
      <position kp="200" dampratio="1" inheritrange="1"/>
      <default class="piper_wrist">
        <position kp="50" dampratio="1" inheritrange="1"/>
      </default>
      <default class="piper_pad">
        <!-- Grip: condim 4 adds torsional friction so a pinched cube does not spin. -->
        <geom type="box" material="piper_pad" condim="4" friction="1.2 0.005 0.0001"
              solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base_link" childclass="piper">
      <inertial pos="-0.00474 2.6e-5 0.04145" mass="1.02"
                diaginertia="0.0017 0.002074 0.002074"/>
      <geom name="base_col" type="cylinder" pos="0 0 0.05" size="0.055 0.05"
            material="piper_dark"/>

      <body name="link1" pos="0 0 0.123" gravcomp="1">
        <inertial pos="0.00032 -0.00041 -0.00348" mass="0.71"
                  diaginertia="0.0006494 0.0006494 0.0007189"/>
        <joint name="joint1" range="-2.618 2.618"/>
        <geom name="link1_col" type="cylinder" pos="0 0 -0.005" size="0.045 0.03"/>

        <body name="link2" quat="0.04800844 -0.04801344 -0.7054761 -0.70547386" gravcomp="1">
          <inertial pos="0.21852 -0.00861 0.00126" mass="1.16"
                    diaginertia="0.000522 0.008961 0.008961"/>
          <joint name="joint2" range="0 3.14"/>
          <geom name="link2_col" type="capsule" fromto="0.045 0 0 0.265 0 0" size="0.028"/>

          <body name="link3" pos="0.28503 0 0" quat="0.62399622 0 0 -0.78142736" gravcomp="1">
            <inertial pos="-0.01999 -0.14808 -0.00053" mass="0.5"
                      diaginertia="0.0026823 0.0001563 0.0026823"/>
            <joint name="joint3" range="-2.967 0"/>
            <geom name="link3_col" type="capsule" fromto="-0.004 -0.04 0 -0.02 -0.21 0"
                  size="0.022"/>

            <body name="link4" pos="-0.021984 -0.25075 0" quat="0.70710548 0.70710808 0 0"
                  gravcomp="1">
              <inertial pos="0.00013 -0.00076 -0.00394" mass="0.38"
                        diaginertia="0.0002692 0.0002692 0.000228"/>
              <joint name="joint4" range="-1.745 1.745"/>
              <geom name="link4_col" type="cylinder" pos="0 0 -0.012" size="0.028 0.022"/>

              <body name="link5" quat="0.70710548 -0.70710808 0 0" gravcomp="1">
                <inertial pos="0.00018 -0.06104 -0.00227" mass="0.383"
                          diaginertia="0.0004053 0.0001723 0.0004053"/>
                <joint name="joint5" range="-1.22 1.22"/>
                <geom name="link5_col" type="capsule" fromto="0 -0.035 0 0 -0.065 0"
                      size="0.026"/>
                <!-- Wrist point (the J4/J5 axes' intersection) kept inside the workspace box
                     by the safety filter. -->
                <site name="wrist" pos="0 0 0"/>

                <body name="link6" pos="8.8259e-5 -0.091 0" quat="0.70710548 0.70710808 0 0"
                      gravcomp="1">
                  <inertial pos="-3e-5 6e-5 0.04618" mass="0.007"
                            diaginertia="1.6e-6 1.6e-6 3.2e-6"/>
                  <joint name="joint6" range="-2.0944 2.0944"/>
                  <!-- The J6 flange (the URDF's link6 frame): the check-value frame. -->
                  <site name="flange" pos="0 0 0"/>

                  <!-- gripper_base: a fixed child of link6 at its origin. -->
                  <body name="gripper_base" gravcomp="1">
                    <inertial pos="-0.00018 8e-5 0.03214" mass="0.45"
                              diaginertia="0.0004875 0.0002775 0.0003975"/>
                    <geom name="gripper_housing_col" type="box" pos="0 0 0.035"
                          size="0.025 0.045 0.035" material="piper_dark"/>
                    <geom name="gripper_rail_col" type="box" pos="0 0 0.0885"
                          size="0.012 0.045 0.0185" material="piper_dark"/>
                    <!-- TCP: the vendor's tool offset, between the pads (see the header). -->
                    <site name="tcp" pos="0 0 0.145" quat="0.70710678 0 -0.70710678 0"/>
                    <!-- Wrist camera on the housing's -x face (forward at the home pose),
                         looking along the approach axis, tilted 23 deg toward the fingertips;
                         image up = away from the gripper axis. -->
                    <site name="camera_mount" pos="-0.045 0 0.045"/>
                    <camera name="wrist_cam" pos="-0.045 0 0.045"
                            xyaxes="0 -1 0 -0.9205 0 0.3907" fovy="75"/>

                    <body name="link7" pos="0 0 0.1358" gravcomp="1">
                      <inertial pos="0 -0.003 -0.0023" mass="0.025"
                                diaginertia="4.4e-6 5.1e-6 1.0e-6"/>
                      <joint name="joint7" type="slide" axis="0 -1 0" range="0 0.035"
                             actuatorgravcomp="false"/>
                      <geom name="link7_pad" class="piper_pad" pos="0 -0.003 -0.0023"
                            size="0.01 0.003 0.0235"/>
                    </body>

                    <body name="link8" pos="0 0 0.1358" gravcomp="1">
                      <inertial pos="0 0.003 -0.0023" mass="0.025"
                                diaginertia="4.4e-6 5.1e-6 1.0e-6"/>
                      <joint name="joint8" type="slide" axis="0 -1 0" range="-0.035 0"
                             actuatorgravcomp="false"/>
                      <geom name="link8_pad" class="piper_pad" pos="0 0.003 -0.0023"
                            size="0.01 0.003 0.0235"/>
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

  <contact>
    <!-- base_link is welded to the world, so MuJoCo's parent filter does not cover it. -->
    <exclude name="piper_base_link1" body1="base_link" body2="link1"/>
    <!-- The folded rest pose lays link2 along the top of the base. -->
    <exclude name="piper_base_link2" body1="base_link" body2="link2"/>
    <!-- Closed fingers touch each other (jaw gap 0). -->
    <exclude name="piper_fingers" body1="link7" body2="link8"/>
  </contact>

  <equality>
    <joint name="finger_mirror" joint1="joint8" joint2="joint7" polycoef="0 -1 0 0 0"/>
  </equality>

  <actuator>
    <position name="joint1" class="piper" joint="joint1" forcerange="-24 24"/>
    <position name="joint2" class="piper" joint="joint2" forcerange="-32 32"/>
    <position name="joint3" class="piper" joint="joint3" forcerange="-24 24"/>
    <position name="joint4" class="piper_wrist" joint="joint4" forcerange="-8 8"/>
    <position name="joint5" class="piper_wrist" joint="joint5" forcerange="-8 8"/>
    <position name="joint6" class="piper_wrist" joint="joint6" forcerange="-8 8"/>
    <!-- Both fingers together: kp 400 N/m squeezes a 3 cm cube with ~6 N (target 0). -->
    <position name="gripper" class="piper" joint="joint7" kp="400" dampratio="1"
              forcerange="-20 20"/>
  </actuator>
</mujoco>
