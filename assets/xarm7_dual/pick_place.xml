<!--
  Pick-and-place scene: the room (scene.xml), a green 0.05 m, 0.1 kg cube on a free joint and
  a red target disc (radius 0.02 m, no collision) on the floor. The scene builder adds the two
  rails and arms; reset moves the cube to its sampled pose.
-->
<mujoco model="mvs_pick_place">
  <include file="scene.xml"/>

  <worldbody>
    <body name="cube" pos="0.45 0 0.025">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.025 0.025 0.025" mass="0.1" contype="8"
            conaffinity="15" condim="4" friction="1.0 0.01 0.0001" rgba="0.15 0.7 0.25 1"/>
    </body>
    <body name="target" pos="0.45 0.1 0">
      <geom name="target" type="cylinder" size="0.02 0.0005" pos="0 0 0.0005" contype="0"
            conaffinity="0" rgba="0.85 0.1 0.1 1"/>
      <site name="target" group="4" size="0.005"/>
    </body>
  </worldbody>
</mujoco>
