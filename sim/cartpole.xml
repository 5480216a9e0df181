<!-- Cart-pole of thesis 4.3: OpenAI gym's InvertedPendulum (inverted_pendulum.xml), with
     two deliberate changes, both for the thesis' numbers:
     - timestep 0.01 s (gym: 0.02 s with frame_skip 2, i.e. 25 Hz control); the plant
       runs 2 substeps per 0.02 s control period = 50 Hz (thesis 4.3.1).
     - the motor has gear 1 and ctrlrange -10 10, so the action is the force on the cart
       in newtons, |u| <= 10 N (thesis 4.3.2). Gym has gear 100 and ctrlrange -3 3 (±300 N).
     Everything else is gym's: RK4, damping 1 on both joints, density-derived masses
     (cart capsule r 0.1, half-length 0.1: 10.5 kg; pole capsule r 0.049 from 0 0 0 to
     0.001 0 0.6: 5.0 kg), rail ±1 m, hinge ±90°.
     State [x, theta, xdot, thetadot] = joints slider, hinge; site `tip` is the pole tip. -->
<mujoco model="cartpole">
  <compiler inertiafromgeom="true" angle="degree"/>
  <default>
    <joint armature="0" damping="1" limited="true"/>
    <geom contype="0" friction="1 0.1 0.1" rgba="0.7 0.7 0 1"/>
  </default>
  <option gravity="0 0 -9.81" integrator="RK4" timestep="0.01"/>
  <worldbody>
    <light diffuse=".8 .8 .8" pos="0 -2 3" dir="0 1 -1"/>
    <geom name="rail" pos="0 0 0" quat="0.707 0 0.707 0" rgba="0.3 0.3 0.7 1" size="0.02 1" type="capsule" group="3"/>
    <body name="cart" pos="0 0 0">
      <joint axis="1 0 0" name="slider" pos="0 0 0" range="-1 1" type="slide"/>
      <geom name="cart" pos="0 0 0" quat="0.707 0 0.707 0" size="0.1 0.1" type="capsule"/>
      <body name="pole" pos="0 0 0">
        <joint axis="0 1 0" name="hinge" pos="0 0 0" range="-90 90" type="hinge"/>
        <geom fromto="0 0 0 0.001 0 0.6" name="cpole" rgba="0 0.7 0.7 1" size="0.049 0.3" type="capsule"/>
        <site name="tip" pos="0.001 0 0.6" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-10 10" gear="1" joint="slider" name="slide"/>
  </actuator>
</mujoco>
