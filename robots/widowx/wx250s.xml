<!--
  Trossen / Interbotix WidowX 250 6DOF (wx250s), hand-written MJCF.

  Kinematics, joint limits, masses and centres of mass follow the published Interbotix
  description (see the project's reference notes). ONE file serves MuJoCo (simulation, mink IK)
  and Pinocchio (pinocchio.buildModelFromMJCF: FK, Jacobians, gravity).

  Frames and units: metres, radians, kilograms. The base frame is the world frame of this file
  (base_link sits at the origin, z up, x forward). All joint origins have rpy = 0, so every
  body frame is parallel to base_link at q = 0; joint axes are given as vectors.

  Modelling choices (not in the reference):
  - Principal inertias are assigned to the nearest link axes (the principal frames of the public
    description are tilted by a few degrees only).
  - gripper_link and gripper_bar_link carry their published mass and COM; their inertias are
    uniform-box estimates (gripper 45 x 60 x 35 mm, bar 20 x 90 x 20 mm) because the reference
    gives none. Helper frames (ee_arm = the bar frame, fingers_link, TCP) are sites: massless.
  - Collision geometry is capsules and boxes. The finger pads' inner faces lie 9 mm inboard of
    the finger joint frame, so the jaw gap is 2 * (finger_position - 0.009): 12 mm closed
    (0.015) and 56 mm open (0.037).
  - Position actuators: kp 50 (fingers 200), dampratio 0.95; forcerange = 1.75 x the Interbotix
    effort rating, so the shoulder gets the +-35 N.m that works in MuJoCo for this arm and the
    small wrist servos stay proportionally weaker. The gripper actuator drives left_finger; the
    equality constraint `finger_mirror` keeps right_finger = -left_finger, so its +-10 N range
    covers two fingers of 5 N each.

  Attaching into a larger scene (recommended: MjSpec):
      scene = mujoco.MjSpec.from_file("table.xml")
      arm = mujoco.MjSpec.from_file(".../robots/widowx/wx250s.xml")
      frame = scene.worldbody.add_frame(pos=[x, y, z])      # where the base goes
      frame.attach_body(arm.body("base_link"), "wx/", "")   # every name gets the prefix "wx/"
  The child's <option> is not copied by attach: the scene must set integrator="implicitfast",
  cone="elliptic", impratio="10" itself (timestep 0.002 s = 500 Hz servo rate); where they
  differ MuJoCo keeps the scene's values and warns (also into MUJOCO_LOG.TXT). All default
  classes and the materials are prefixed "wx250s" so an <include> of this file does not clash
  with a scene's own classes; but with <include> the <option> and <compiler angle="radian">
  below apply to the whole scene, which is why attach is the recommended way. Every body has
  an explicit <inertial>, so geoms never add mass.
  The file defines no lights, keyframes or floor: those belong to the scene.
-->
<mujoco model="wx250s">
  <compiler angle="radian" autolimits="true"/>

  <option integrator="implicitfast" cone="elliptic" impratio="10"/>

  <asset>
    <material name="wx250s_black" rgba="0.12 0.12 0.12 1"/>
    <material name="wx250s_pad" rgba="0.35 0.35 0.38 1"/>
  </asset>

  <default>
    <default class="wx250s">
      <joint axis="0 1 0" frictionloss="0.1" armature="0.1"/>
      <geom material="wx250s_black" contype="1" conaffinity="1" condim="3" group="0"/>
      <site group="4" size="0.005" rgba="1 0.4 0 1"/>
      <position kp="50" dampratio="0.95" inheritrange="1"/>
      <default class="wx250s_pad">
        <!-- Grip: condim 4 adds torsional friction so a pinched cube does not spin. -->
        <geom type="box" material="wx250s_pad" condim="4" friction="1.2 0.005 0.0001"
              solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base_link" childclass="wx250s">
      <inertial pos="-0.0380446 0.000613892 0.0193354" mass="0.538736"
                diaginertia="0.00212 0.00069 0.00253"/>
      <geom name="base_col" type="box" pos="-0.025 0 0.03" size="0.06 0.055 0.03"/>

      <body name="shoulder_link" pos="0 0 0.072">
        <inertial pos="2.23482e-5 4.14609e-5 0.0066287" mass="0.480879"
                  diaginertia="0.00038 0.00056 0.00059"/>
        <joint name="waist" axis="0 0 1" range="-3.14158265 3.14158265"/>
        <geom name="shoulder_col" type="cylinder" pos="0 0 0.015" size="0.04 0.02"/>

        <body name="upper_arm_link" pos="0 0 0.03865">
          <inertial pos="0.0171605 2.725e-7 0.191323" mass="0.430811"
                    diaginertia="0.00346 0.00364 0.00040"/>
          <joint name="shoulder" axis="0 1 0" range="-1.88496 1.98968"/>
          <geom name="upper_arm_col" type="capsule" fromto="0 0 0.03 0.04975 0 0.25"
                size="0.022"/>

          <body name="upper_forearm_link" pos="0.04975 0 0.25">
            <inertial pos="0.107963 0.000115876 0" mass="0.234589"
                      diaginertia="0.00004 0.00089 0.00089"/>
            <joint name="elbow" axis="0 1 0" range="-2.14675 1.60570"/>
            <geom name="upper_forearm_col" type="capsule" fromto="0.02 0 0 0.165 0 0"
                  size="0.02"/>

            <body name="lower_forearm_link" pos="0.175 0 0">
              <inertial pos="0.0374395 0.00522252 0" mass="0.220991"
                        diaginertia="0.00006 0.00017 0.00018"/>
              <joint name="forearm_roll" axis="1 0 0" range="-3.14158265 3.14158265"/>
              <geom name="lower_forearm_col" type="capsule" fromto="0.01 0 0 0.055 0 0"
                    size="0.02"/>

              <body name="wrist_link" pos="0.075 0 0">
                <inertial pos="0.04236 -1.0663e-5 0.010577" mass="0.084957"
                          diaginertia="3.1e-5 2.7e-5 3.3e-5"/>
                <joint name="wrist_angle" axis="0 1 0" range="-1.74533 2.14675"/>
                <geom name="wrist_col" type="box" pos="0.035 0 0.008" size="0.02 0.018 0.02"/>
                <!-- Wrist point kept inside the workspace box by the safety filter. -->
                <site name="wrist" pos="0 0 0"/>

                <body name="gripper_link" pos="0.065 0 0">
                  <inertial pos="0.021631 2.516e-7 0.01141" mass="0.072885"
                            diaginertia="2.93e-5 1.97e-5 3.42e-5"/>
                  <joint name="wrist_rotate" axis="1 0 0" range="-3.14158265 3.14158265"/>
                  <geom name="gripper_col" type="box" pos="0.015 0 0.005"
                        size="0.025 0.028 0.02"/>
                  <!-- Wrist camera mount on top of the gripper; the camera looks along the
                       gripper's x axis, tilted down toward the fingertips. -->
                  <site name="camera_mount" pos="0 0 0.045"/>
                  <camera name="wrist_cam" pos="0 0 0.045" xyaxes="0 -1 0 0.3908 0 0.9205"
                          fovy="75"/>

                  <!-- ee_arm_link and gripper_bar_link share this frame. -->
                  <body name="gripper_bar_link" pos="0.043 0 0">
                    <inertial pos="0.009687 8.2e-7 0.004962" mass="0.034199"
                              diaginertia="2.42e-5 2.28e-6 2.42e-5"/>
                    <geom name="gripper_bar_col" type="box" pos="0.01 0 0"
                          size="0.01 0.045 0.012"/>

                    <!-- fingers_link (0.023 m ahead of the bar) and the TCP are massless helper
                         frames; here they are a site, and the finger bodies sit at their origin.
                         TCP ee_gripper = fingers_link + 0.027575 m along x. -->
                    <site name="fingers_link" pos="0.023 0 0"/>
                    <site name="ee_gripper" pos="0.050575 0 0"/>

                    <body name="left_finger_link" pos="0.023 0 0">
                      <inertial pos="0.013816 0 0" mass="0.016246"
                                diaginertia="4.8e-6 1.5e-6 3.7e-6"/>
                      <joint name="left_finger" type="slide" axis="0 1 0" range="0.015 0.037"/>
                      <geom name="left_pad" class="wx250s_pad" pos="0.028 -0.005 0"
                            size="0.012 0.004 0.01"/>
                    </body>

                    <body name="right_finger_link" pos="0.023 0 0">
                      <inertial pos="0.013816 0 0" mass="0.016246"
                                diaginertia="4.8e-6 1.5e-6 3.7e-6"/>
                      <joint name="right_finger" type="slide" axis="0 1 0"
                             range="-0.037 -0.015"/>
                      <geom name="right_pad" class="wx250s_pad" pos="0.028 0.005 0"
                            size="0.012 0.004 0.01"/>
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
    <exclude name="wx250s_base_shoulder" body1="base_link" body2="shoulder_link"/>
  </contact>

  <equality>
    <joint name="finger_mirror" joint1="right_finger" joint2="left_finger"
           polycoef="0 -1 0 0 0"/>
  </equality>

  <actuator>
    <position name="waist" class="wx250s" joint="waist" forcerange="-17.5 17.5"/>
    <position name="shoulder" class="wx250s" joint="shoulder" forcerange="-35 35"/>
    <position name="elbow" class="wx250s" joint="elbow" forcerange="-26.25 26.25"/>
    <position name="forearm_roll" class="wx250s" joint="forearm_roll" forcerange="-3.5 3.5"/>
    <position name="wrist_angle" class="wx250s" joint="wrist_angle" forcerange="-8.75 8.75"/>
    <position name="wrist_rotate" class="wx250s" joint="wrist_rotate"
              forcerange="-1.75 1.75"/>
    <position name="gripper" class="wx250s" joint="left_finger" kp="200" dampratio="1"
              forcerange="-10 10"/>
  </actuator>
</mujoco>
