<!--
  OpenArm v10 (Enactic), ONE right arm (reflect = +1): 7 DOF + parallel gripper,
  hand-written MJCF.

  Kinematics, joint limits and link masses follow openarm_description v10
  (docs/can-protocols.md, 'OpenArm v10 kinematics and limits'). ONE file serves MuJoCo
  (simulation, mink IK) and Pinocchio (pinocchio.buildModelFromMJCF: FK, Jacobians, gravity).

  Frames and units: metres, radians, kilograms. The base frame is the world frame of this file
  (link0 sits at the origin on the table, z up, x forward): a table mount, J1 vertical. At
  q = 0 the arm points horizontally to the right (-y): the J2 origin carries rpy (pi/2, 0, 0)
  (quat 0.70710678 0.70710678 0 0), every other origin has rpy 0. Axes: J1 +z, J2 -x, J3 +z,
  J4 +y, J5 +z, J6 +x, J7 +y of their own frames. The hand hangs off link7 through two fixed
  frames: link8 at (1e-6, 0.0205, 0), the hand at (0, -0.025, 0.1001) from link8 (folded into
  one body offset here: Pinocchio's MJCF parser loses the offset of a joint-less body nested
  in another, 20.5 mm of TCP error); the TCP ("hand_tcp") lies 0.08 m further along the
  hand's z axis (the approach axis).

  Modelling choices (not in the reference):
  - Inertias. The reference gives link masses only. Centres of mass and principal inertias are
    those of a public MJCF export of the same v10 description (link0..link3 carry exactly the
    reference masses there); for link4..link7, whose masses there differ from the reference
    (0.635 / 0.616 / 0.475 / 0.466 kg), the inertias are scaled by the mass ratio. Principal
    axes are taken along the link axes (the export does the same). All satisfy the triangle
    inequality (tests/robot/test_openarm.py).
  - The hand (0.15 kg) and fingers (0.036 kg each) are not in the reference: the public
    export's values.
  - Fingers: the vendor's finger joints both run 0 .. 0.044 m on opposite axes; here, as in
    the WidowX model, the left finger "finger_joint1" slides +y (0 .. 0.044) and the right
    "finger_joint2" slides along the same +y axis over -0.044 .. 0, kept at -finger_joint1 by
    the equality constraint `finger_mirror` (the loader's convention: right = -left). The pads'
    inner faces are the finger frames' y = 0 planes and the finger bodies sit on the hand axis,
    so the jaw gap is twice the finger position (88 mm at the range end; robot.toml opens to
    60 mm). Closed fingers touch each other: that pair is excluded from contacts.
  - TCP: the vendor's hand_tcp. The pads run from 0.015 m (the finger joint frames) to 0.092 m
    along the hand's z axis: the TCP lies between them, 12 mm above the fingertips. The TCP
    site's x axis is the approach direction (hand z) and its y axis the finger axis (hand y),
    the WidowX/Bridge convention (vote_ctrl/sim/expert.py POINT_DOWN).
  - Collision geometry is capsules, cylinders and boxes around the motors and links.
  - Position actuators (the MIT law tau = kp (q_des - q) + kd (v_des - qd) + t_ff is a PD
    position servo): kp 300 (J1-J2), 150 (J3-J4), 40 (J5-J7) N.m/rad, dampratio 1, forcerange
    = the joint effort (40 / 27 / 7 N.m). A hardware driver sends gravity as the feed-forward
    t_ff; that is modelled by gravity compensation through the actuators (gravcomp="1" on every
    moving body, actuatorgravcomp on every joint: it counts against forcerange). The gripper
    actuator drives finger_joint1.

  Attaching into a larger scene: as robots/widowx/wx250s.xml (MjSpec attach_body of "link0"
  with a prefix). The child's <option> is not copied by attach: the scene must set
  integrator="implicitfast", cone="elliptic", impratio="10" (timestep 0.002 s). Default
  classes and materials are prefixed "openarm". Every body has an explicit <inertial>, so
  geoms never add mass. No lights, keyframes or floor: those belong to the scene.
-->
<mujoco model="openarm">
  <compiler angle="radian" autolimits="true"/>

  <option integrator="implicitfast" cone="elliptic" impratio="10"/>

  <asset>
    <material name="openarm_black" rgba="0.13 0.13 0.14 1"/>
    <material name="openarm_silver" rgba="0.70 0.71 0.73 1"/>
    <material name="openarm_pad" rgba="0.35 0.35 0.38 1"/>
  </asset>

  <default>
    <default class="openarm">
      <joint axis="0 0 1" frictionloss="0.1" armature="0.1" actuatorgravcomp="true"/>
      <geom material="openarm_black" contype="1" conaffinity="1" condim="3" group="0"/>
      <site group="4" size="0.005" rgba="1 0.4 0 1"/>
      <position kp="300" dampratio="1" inheritrange="1"/>
      <default class="openarm_dm4340">
        <position kp="150" dampratio="1" inheritrange="1"/>
      </default>
      <default class="openarm_dm4310">
        <position kp="40" dampratio="1" inheritrange="1"/>
      </default>
      <default class="openarm_pad">
        <!-- Grip: condim 4 adds torsional friction so a pinched cube does not spin. -->
        <geom type="box" material="openarm_pad" condim="4" friction="1.2 0.005 0.0001"
              solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="openarm">
      <inertial pos="-0.00095 0.00016 0.03077" mass="1.143"
                diaginertia="0.001128 0.000962 0.00147"/>
      <geom name="link0_col" type="cylinder" pos="0 0 0.03" size="0.055 0.03"
            material="openarm_silver"/>

      <body name="link1" pos="0 0 0.0625" gravcomp="1">
        <inertial pos="0.00115 3.3e-5 0.05395" mass="1.142"
                  diaginertia="0.001567 0.001273 0.001016"/>
        <joint name="joint1" range="-1.396263 3.490659"/>
        <geom name="link1_col" type="cylinder" pos="0 0 0.025" size="0.048 0.025"/>

        <body name="link2" pos="-0.0301 0 0.06" quat="0.70710678 0.70710678 0 0" gravcomp="1">
          <inertial pos="0.0084 0 0.03257" mass="0.278"
                    diaginertia="0.000359 0.000376 0.000232"/>
          <joint name="joint2" axis="-1 0 0" range="-1.745329 1.745329"/>
          <!-- The J2 motor (DM8009), axis along x. -->
          <geom name="link2_col" type="cylinder" pos="0.0301 0 0.02" size="0.045 0.02"
                quat="0.70710678 0 0.70710678 0"/>

          <body name="link3" pos="0.0301 0 0.06625" gravcomp="1">
            <inertial pos="-0.0021 0.00055 0.08847" mass="1.074"
                      diaginertia="0.004372 0.004319 0.000661"/>
            <joint name="joint3" range="-1.570796 1.570796"/>
            <geom name="link3_col" type="capsule" fromto="0 0 0.035 0 0.02 0.125" size="0.04"
                  material="openarm_silver"/>

            <body name="link4" pos="0 0.0315 0.15375" gravcomp="1">
              <inertial pos="-0.0029 -0.03031 0.0634" mass="0.56"
                        diaginertia="0.001391 0.001187 0.000974"/>
              <joint name="joint4" axis="0 1 0" range="0 2.443461"/>
              <geom name="link4_col" type="capsule" fromto="0 -0.02 0.035 0 -0.0315 0.075"
                    size="0.035"/>

              <body name="link5" pos="0 -0.0315 0.0955" gravcomp="1">
                <inertial pos="-0.00305 0.00089 0.04308" mass="0.551"
                          diaginertia="0.000379 0.000398 0.00029"/>
                <joint name="joint5" range="-1.570796 1.570796"/>
                <geom name="link5_col" type="capsule" fromto="0 0 0.02 0.01 0 0.085" size="0.032"
                      material="openarm_silver"/>

                <body name="link6" pos="0.0375 0 0.1205" gravcomp="1">
                  <inertial pos="-0.03714 0.00033 -9.5e-5" mass="0.385"
                            diaginertia="0.000116 0.000127 0.000129"/>
                  <joint name="joint6" axis="1 0 0" range="-0.785398 0.785398"/>
                  <!-- Wrist point (the J6 origin) kept inside the workspace box by the safety
                       filter. -->
                  <site name="wrist" pos="0 0 0"/>
                  <geom name="link6_col" type="capsule" fromto="-0.012 0 0 -0.03 0 0"
                        size="0.028"/>

                  <body name="link7" pos="-0.0375 0 0" gravcomp="1">
                    <inertial pos="6.9e-5 -0.01766 0.06652" mass="0.386"
                              diaginertia="0.000529 0.000412 0.000283"/>
                    <joint name="joint7" axis="0 1 0" range="-1.570796 1.570796"/>
                    <geom name="link7_col" type="capsule" fromto="0 -0.0045 0.035 0 -0.0045 0.075"
                          size="0.03"/>

                    <!-- The hand: a fixed child of link7 (a body without joints) at link8
                         (1e-6, 0.0205, 0) + hand (0, -0.025, 0.1001) = (1e-6, -0.0045, 0.1001).
                         link8 (massless, no geometry) is folded into this offset: Pinocchio's
                         MJCF parser drops the offset of a nested joint-less body. -->
                    <body name="hand" pos="1e-6 -0.0045 0.1001" gravcomp="1">
                      <inertial pos="0 0.002 0.01" mass="0.15"
                                diaginertia="0.0001 0.00025 0.00017"/>
                      <geom name="hand_col" type="box" pos="0 0 0.0" size="0.025 0.052 0.014"
                            material="openarm_silver"/>
                      <!-- TCP: the vendor's hand_tcp, between the pads. -->
                      <site name="hand_tcp" pos="0 0 0.08" quat="0.70710678 0 -0.70710678 0"/>
                      <!-- Wrist camera on the hand's -x face (forward at the home pose),
                           looking along the approach axis, tilted 23 deg toward the
                           fingertips; image up = away from the gripper axis. -->
                      <site name="camera_mount" pos="-0.04 0 0.02"/>
                      <camera name="wrist_cam" pos="-0.04 0 0.02"
                              xyaxes="0 -1 0 -0.9205 0 0.3907" fovy="75"/>

                      <body name="left_finger" pos="0 0 0.015" gravcomp="1">
                        <inertial pos="0 0.003 0.0385" mass="0.036"
                                  diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <joint name="finger_joint1" type="slide" axis="0 1 0" range="0 0.044"
                               actuatorgravcomp="false"/>
                        <geom name="left_pad" class="openarm_pad" pos="0 0.003 0.0385"
                              size="0.01 0.003 0.0385"/>
                      </body>

                      <body name="right_finger" pos="0 0 0.015" gravcomp="1">
                        <inertial pos="0 -0.003 0.0385" mass="0.036"
                                  diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <joint name="finger_joint2" type="slide" axis="0 1 0"
                               range="-0.044 0" actuatorgravcomp="false"/>
                        <geom name="right_pad" class="openarm_pad" pos="0 -0.003 0.0385"
                              size="0.01 0.003 0.0385"/>
                      </body>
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
    <!-- link0 is welded to the world, so MuJoCo's parent filter does not cover it; the
         shoulder motors also sit close together (the vendor excludes the same pairs). -->
    <exclude name="openarm_link0_link1" body1="link0" body2="link1"/>
    <exclude name="openarm_link0_link2" body1="link0" body2="link2"/>
    <exclude name="openarm_link1_link3" body1="link1" body2="link3"/>
    <exclude name="openarm_link5_link7" body1="link5" body2="link7"/>
    <!-- Closed fingers touch each other (jaw gap 0). -->
    <exclude name="openarm_fingers" body1="left_finger" body2="right_finger"/>
  </contact>

  <equality>
    <joint name="finger_mirror" joint1="finger_joint2" joint2="finger_joint1"
           polycoef="0 -1 0 0 0"/>
  </equality>

  <actuator>
    <position name="joint1" class="openarm" joint="joint1" forcerange="-40 40"/>
    <position name="joint2" class="openarm" joint="joint2" forcerange="-40 40"/>
    <position name="joint3" class="openarm_dm4340" joint="joint3" forcerange="-27 27"/>
    <position name="joint4" class="openarm_dm4340" joint="joint4" forcerange="-27 27"/>
    <position name="joint5" class="openarm_dm4310" joint="joint5" forcerange="-7 7"/>
    <position name="joint6" class="openarm_dm4310" joint="joint6" forcerange="-7 7"/>
    <position name="joint7" class="openarm_dm4310" joint="joint7" forcerange="-7 7"/>
    <!-- Both fingers together: kp 400 N/m squeezes a 3 cm cube with ~6 N (target 0). -->
    <position name="gripper" class="openarm" joint="finger_joint1" kp="400" dampratio="1"
              forcerange="-20 20"/>
  </actuator>
</mujoco>
