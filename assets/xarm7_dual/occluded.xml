<!--
  Occluded pick-and-place scene: the room (scene.xml), a screen wall standing on the floor
  between the camera's start position and the cube's start region, the green cube (as in
  pick_place.xml) and the red target disc behind the wall. The wall is a static world geom:
  the IK model keeps it and keeps the arms clear of it. It is in geom group 2, the group the
  scripted expert's line-of-sight rays test. See README.md, "occluded.xml".
-->
<mujoco model="mvs_occluded">
  <include file="scene.xml"/>

  <worldbody>
    <geom name="screen" type="box" size="0.20 0.01 0.12" pos="0.50 0 0.12" group="2"
          contype="1" conaffinity="14" condim="3" friction="0.8 0.005 0.0001"
          rgba="0.45 0.5 0.62 1"/>
    <body name="cube" pos="0.45 0.15 0.025">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.025 0.025 0.025" mass="0.1" contype="8"
            conaffinity="15" condim="4" friction="1.0 0.01 0.0001" rgba="0.15 0.7 0.25 1"/>
    </body>
    <body name="target" pos="0.45 0.33 0">
      <geom name="target" type="cylinder" size="0.02 0.0005" pos="0 0 0.0005" contype="0"
            conaffinity="0" rgba="0.85 0.1 0.1 1"/>
      <site name="target" group="4" size="0.005"/>
    </body>
  </worldbody>
</mujoco>
