<!-- Insertion with an obstacle (thesis 4.5, Figure 4.12): insertion.xml unchanged (same
     arm, block, keyframes and targets) plus a wall between the start pose and the hole.
     Wall: x 0.31 .. 0.32, y -0.15 .. 0.15, z 0 .. 0.12; the peg starts 2 cm in front of it
     (peg surface at x = 0.29) and the block's -x face is 2.85 cm behind it (x = 0.3485). -->
<mujoco model="insertion-obstacle">
  <include file="insertion.xml"/>
  <worldbody>
    <geom name="obstacle" class="fixed" type="box" pos="0.315 0 0.06" size="0.005 0.15 0.06" rgba="0.3 0.5 0.8 1"/>
  </worldbody>
</mujoco>
