<!--
  Tabletop scene for a table-mounted arm (vote_ctrl/sim/scene.py builds the full model).

  Frame: the world frame of this file IS the robot base frame: x forward, z up, the table top
  is the plane z = 0 and the arm's base stands on it at the origin. Units: m, rad, kg.

  This file holds what does not depend on the robot or the task: physics options, rendering
  settings, lights, the table and floor, and the fixed third-person camera. scene.py loads it
  with mujoco.MjSpec, attaches the robot's MJCF at the origin (names prefixed "robot/") and
  adds the task's objects (cubes, bowl) from the task file. It also loads on its own (e.g. in
  MuJoCo's viewer) as an empty table.

  Physics (robots/widowx/wx250s.xml: <option> is not copied by attach, so it is set here):
  implicitfast integrator, elliptic friction cones, impratio 10; timestep 0.002 s (= the
  500 Hz servo rate; scene.py can override it).

  Rendering: the offscreen buffer is 1024 x 1024, the largest image that can be rendered
  (policy images are 224 x 224 or smaller; videos up to this size). No light casts shadows:
  in software rendering (Mesa llvmpipe, 2 cores) a shadow map costs ~10 ms per image: 224 x 224
  takes ~18 ms with it and ~6.5 ms without (vote_ctrl/sim/render.py). Set castshadow="true" on
  the "key" light to get them.
-->
<mujoco model="tabletop">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <visual>
    <global offwidth="1024" offheight="1024" azimuth="160" elevation="-30"/>
    <quality shadowsize="1024"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <map znear="0.01" zfar="20"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.78 0.82"
             rgb2="0.35 0.38 0.42" width="64" height="64"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.42 0.40 0.38"
             rgb2="0.36 0.34 0.32" width="128" height="128"/>
    <material name="floor" texture="floor" texrepeat="8 8" reflectance="0"/>
    <!-- A light wooden table top, like the Bridge toy-kitchen surfaces. -->
    <material name="table" rgba="0.72 0.60 0.46 1" specular="0.1" shininess="0.1"/>
    <material name="table_leg" rgba="0.30 0.26 0.22 1"/>
  </asset>

  <worldbody>
    <light name="key" directional="true" pos="0.3 -0.4 1.5" dir="-0.1 0.25 -1"
           diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="fill" directional="true" pos="-0.5 0.5 1.2" dir="0.4 -0.3 -1"
           diffuse="0.25 0.25 0.25" specular="0 0 0" castshadow="false"/>

    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.05" material="floor"/>
    <!-- Table top: x -0.25..0.75, y -0.45..0.55, top face at z = 0. -->
    <geom name="table" type="box" pos="0.25 0.05 -0.02" size="0.5 0.5 0.02" material="table"
          friction="1 0.005 0.0001"/>
    <geom name="table_leg_1" type="box" pos="-0.2 -0.4 -0.385" size="0.025 0.025 0.345"
          material="table_leg" contype="0" conaffinity="0"/>
    <geom name="table_leg_2" type="box" pos="0.7 -0.4 -0.385" size="0.025 0.025 0.345"
          material="table_leg" contype="0" conaffinity="0"/>
    <geom name="table_leg_3" type="box" pos="-0.2 0.5 -0.385" size="0.025 0.025 0.345"
          material="table_leg" contype="0" conaffinity="0"/>
    <geom name="table_leg_4" type="box" pos="0.7 0.5 -0.385" size="0.025 0.025 0.345"
          material="table_leg" contype="0" conaffinity="0"/>

    <!-- Third-person camera like BridgeData V2's over-the-shoulder view: behind the robot
         base, to its right and above it, looking forward, left and down across the arm at
         the workspace (optical axis through (0.27, 0.05, 0) on the table). SimplerEnv's
         "3rd_view_camera" sits closer (0.16 m to the right of the base, 0.36 m up) and crops
         the near edge of the workspace; this one is pulled back so the whole Bridge
         evaluation workspace x 0.10..0.45, y -0.15..0.25 on the table lies inside a square
         image (tests/sim/test_mujoco_driver.py checks its corners). -->
    <camera name="third_person" pos="-0.12 -0.32 0.48" fovy="48"
            xyaxes="0.68826 -0.72546 0 0.48318 0.4584 0.74593"/>

    <!-- The policy's camera: the same over-the-shoulder side, closer and narrower, framing the
         cube placement area (x 0.20..0.38, y -0.12..0.20 from 0 to 0.15 m up stays within
         92 % of the half-width of a square image) so a 64 px image shows each cube over
         ~5 px, where third_person gives ~3 px. Optical axis through (0.29, 0.04, 0.04). -->
    <camera name="policy" pos="-0.05 -0.26 0.40" fovy="44"
            xyaxes="0.66162 -0.74984 0 0.46625 0.41140 0.78318"/>

    <!-- The --video camera (vote_ctrl/sim/video.py; no policy sees it): the whole task from
         the side and a little in front, at a distance, so that the arm (black, which from
         behind it fills the foreground) stands beside the cubes rather than in front of them.
         1.1 m from its optical axis point (0.185, -0.009, 0.171), 70 degrees to the right of
         the x axis (azimuth -70) and 24 degrees above the table. In a 4:3 image it frames the
         base, every robot's whole reach (WidowX, PiPER, OpenArm: their bodies over a scripted
         pick_cube episode) and the placement rectangles of all three from the table to 0.15 m
         above it (room for the lift); tests/sim/test_video.py checks the workspace corners. -->
    <camera name="video" pos="0.529 -0.953 0.618" fovy="30.7"
            xyaxes="0.93969 0.34202 0 -0.13911 0.38221 0.91355"/>
  </worldbody>
</mujoco>
