<!-- Peg-in-hole insertion (thesis 4.4): one 7-joint torque-controlled arm in the spirit of
     one ABB YuMi arm, a cylindrical peg on its flange and a block with a tight square hole.

     Units: m, kg, s, rad. World z is up, the table is the plane z = 0.
     Arm: pedestal to z = 0.30; joints j1 yaw (z) at z = 0.30, j2 pitch (y) at z = 0.35
     (shoulder S), j3 roll, j4 pitch (elbow, 0.25 m from S), j5 roll, j6 pitch (wrist,
     0.25 m from the elbow), j7 roll; flange 0.04 m past the wrist, peg 0.10 m long
     below the flange (wrist to peg tip 0.16 m). Reach from S to the peg tip 0.66 m.
     At q = 0 the arm points straight up; positive pitch tilts a link from +z toward +x.
     Link masses 0.8 0.6 0.5 0.4 0.3 0.2 0.15 kg (3.0 kg in all), inertias from the
     capsule geoms. Every arm body has gravcomp="1", so zero torque holds any pose and the
     thesis' torque limits [6 6 6 2 1 1 1] N m only have to move the arm.
     Joint damping 1.0 1.0 1.0 0.5 0.2 0.2 0.2 N m s/rad, armature 0.3 0.3 0.2 0.2 0.15
     0.15 0.15 kg m^2: the reflected rotor inertia of geared drives (rotor ~1e-5 kg m^2
     times gear ratio ~100 squared). It dominates the link inertias and keeps the thesis'
     20 Hz PD (Kp 10, Kd 3) stable: Kd * 0.05 s / inertia <= 1 on every joint. With a
     wrist armature of 0.01 that PD chatters between the torque limits.

     Block (world-fixed, centre x = 0.40, y = 0): base plate z 0 .. 0.02, four walls z
     0.02 .. 0.07, wall thickness 0.04 m, outer size 0.103 x 0.103 m. The hole is a
     0.023 x 0.023 m square, 0.05 m deep (bottom at z = 0.02, top at z = 0.07); the peg is a
     cylinder of diameter 0.020 m: clearance 3 mm in width.
     Contacts: stiff (solref 0.005 1, solimp 0.95 0.99 0.001; timestep 0.002 s = 2.5
     steps per contact time constant), friction 0.5. Arm links and peg have contype 1 conaffinity 0 (no arm self-collision);
     block walls and the table have contype 0 conaffinity 1 (the arm and peg collide with
     them, the world with itself does not).

     Keyframes: "start" has the vertical peg beside the block with its tip at
     (0.28, 0, 0.03), below the block's top (0.07), so the direct (Cartesian) path to the
     hole runs through the -x wall (thesis Figure 4.2). "inserted" has the vertical peg in
     the hole with its tip at (0.40, 0, 0.022), 2 mm above the hole bottom. Both are arm
     configurations with the elbow swivelled out of the x-z plane (the 7-joint arm has
     two redundant degrees of freedom for a vertical peg at a given point, one of them
     j7, which does not move the peg): found numerically so that the straight joint-space
     line from "start" to "inserted" carries the peg around and above the block's walls
     (peg axis >= 1.4 cm from every wall, >= 1.5 cm above the table, elbow and wrist
     above 6 cm) instead of through the -x wall, as a real arm's joint-space motion does.
     The elbow-up planar pose (j1 = j3 = j5 = j7 = 0) puts the peg at the same points
     (tests/plant_insertion.rs). Measured: the PD (Kp 10, Kd 3) toward "inserted" jams
     the peg against the block's +y side (64 mm from the target after 5 s); CEM with the
     thesis' settings over the true simulator (tests/insertion_oracle.rs) inserts it in
     35 steps.
     insertion-obstacle.xml includes this file and adds a wall (thesis Figure 4.12). -->
<mujoco model="insertion">
  <compiler angle="radian" inertiafromgeom="true" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="960" offheight="720"/>
  </visual>
  <default>
    <joint limited="true"/>
    <geom contype="1" conaffinity="0" condim="3" friction="0.5 0.005 0.0001" solref="0.005 1" solimp="0.95 0.99 0.001" rgba="0.75 0.75 0.8 1"/>
    <motor ctrllimited="true"/>
    <default class="fixed">
      <geom contype="0" conaffinity="1" rgba="0.55 0.35 0.2 1"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".9 .9 .9" rgb2=".7 .7 .7" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.3 -0.6 1.2" dir="0 0.5 -1" diffuse="0.8 0.8 0.8"/>
    <camera name="side" pos="0.35 -0.9 0.35" xyaxes="1 0 0 0 0.25 1"/>
    <camera name="overview" pos="0.75 -0.5 0.45" xyaxes="0.81 0.59 0 -0.30 0.41 0.87"/>
    <geom name="table" class="fixed" type="plane" size="1 1 0.01" material="grid" rgba="1 1 1 1"/>
    <geom name="pedestal" type="cylinder" fromto="0 0 0 0 0 0.30" size="0.06" contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"/>

    <!-- The block with the hole: base plate and four walls. -->
    <geom name="block_bottom" class="fixed" type="box" pos="0.40 0 0.01" size="0.0515 0.0515 0.01"/>
    <geom name="block_wall_px" class="fixed" type="box" pos="0.4315 0 0.045" size="0.02 0.0515 0.025"/>
    <geom name="block_wall_nx" class="fixed" type="box" pos="0.3685 0 0.045" size="0.02 0.0515 0.025"/>
    <geom name="block_wall_py" class="fixed" type="box" pos="0.40 0.0315 0.045" size="0.0115 0.02 0.025"/>
    <geom name="block_wall_ny" class="fixed" type="box" pos="0.40 -0.0315 0.045" size="0.0115 0.02 0.025"/>

    <body name="link1" pos="0 0 0.30" gravcomp="1">
      <joint name="j1" type="hinge" axis="0 0 1" range="-2.9 2.9" damping="1.0" armature="0.3"/>
      <geom name="g1" type="capsule" fromto="0 0 0 0 0 0.05" size="0.045" mass="0.8"/>
      <body name="link2" pos="0 0 0.05" gravcomp="1">
        <joint name="j2" type="hinge" axis="0 1 0" range="-1.0 2.4" damping="1.0" armature="0.3"/>
        <geom name="g2" type="capsule" fromto="0 0 0 0 0 0.12" size="0.035" mass="0.6"/>
        <body name="link3" pos="0 0 0.12" gravcomp="1">
          <joint name="j3" type="hinge" axis="0 0 1" range="-2.9 2.9" damping="1.0" armature="0.2"/>
          <geom name="g3" type="capsule" fromto="0 0 0 0 0 0.13" size="0.03" mass="0.5"/>
          <body name="link4" pos="0 0 0.13" gravcomp="1">
            <joint name="j4" type="hinge" axis="0 1 0" range="-0.3 2.6" damping="0.5" armature="0.2"/>
            <geom name="g4" type="capsule" fromto="0 0 0 0 0 0.12" size="0.028" mass="0.4"/>
            <body name="link5" pos="0 0 0.12" gravcomp="1">
              <joint name="j5" type="hinge" axis="0 0 1" range="-2.9 2.9" damping="0.2" armature="0.15"/>
              <geom name="g5" type="capsule" fromto="0 0 0 0 0 0.13" size="0.025" mass="0.3"/>
              <body name="link6" pos="0 0 0.13" gravcomp="1">
                <joint name="j6" type="hinge" axis="0 1 0" range="-2.0 2.0" damping="0.2" armature="0.15"/>
                <geom name="g6" type="capsule" fromto="0 0 0 0 0 0.04" size="0.022" mass="0.2"/>
                <body name="link7" pos="0 0 0.04" gravcomp="1">
                  <joint name="j7" type="hinge" axis="0 0 1" range="-2.9 2.9" damping="0.2" armature="0.15"/>
                  <geom name="flange" type="cylinder" fromto="0 0 0 0 0 0.02" size="0.03" mass="0.1" rgba="0.3 0.3 0.35 1"/>
                  <geom name="peg" type="cylinder" fromto="0 0 0.02 0 0 0.12" size="0.010" mass="0.05" rgba="0.85 0.2 0.2 1"/>
                  <site name="peg_top" pos="0 0 0.02" size="0.004"/>
                  <site name="peg_middle" pos="0 0 0.07" size="0.004"/>
                  <site name="peg_tip" pos="0 0 0.12" size="0.004"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m1" joint="j1" ctrlrange="-6 6"/>
    <motor name="m2" joint="j2" ctrlrange="-6 6"/>
    <motor name="m3" joint="j3" ctrlrange="-6 6"/>
    <motor name="m4" joint="j4" ctrlrange="-2 2"/>
    <motor name="m5" joint="j5" ctrlrange="-1 1"/>
    <motor name="m6" joint="j6" ctrlrange="-1 1"/>
    <motor name="m7" joint="j7" ctrlrange="-1 1"/>
  </actuator>
  <keyframe>
    <key name="start" qpos="-0.4944 1.3622 0.5693 1.7396 1.6947 -0.5603 0"/>
    <key name="inserted" qpos="-0.4418 2.3409 2.2246 1.0392 -2.5351 1.5942 0"/>
  </keyframe>
</mujoco>
