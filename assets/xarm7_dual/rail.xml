<!--
  Linear rail along the local y axis with a carriage on a slide joint (travel +-0.37 m) and a
  stiff position servo. The arm base mounts at the site "mount", 0.11 m above the rail's
  origin (the floor). Numbers: README.md.
-->
<mujoco model="rail">
  <compiler angle="radian" autolimits="true"/>

  <worldbody>
    <body name="rail">
      <geom name="beam" type="box" size="0.06 0.55 0.015" pos="0 0 0.015" contype="0"
            conaffinity="0" rgba="0.35 0.35 0.38 1"/>
      <body name="carriage" gravcomp="1">
        <joint name="rail" type="slide" axis="0 1 0" range="-0.37 0.37" damping="50"
               armature="1"/>
        <geom name="carriage" type="box" size="0.1 0.12 0.04" pos="0 0 0.07" mass="2"
              contype="0" conaffinity="0" rgba="0.25 0.3 0.45 1"/>
        <site name="mount" pos="0 0 0.11" group="4" size="0.005"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="rail" joint="rail" kp="20000" kv="1000" ctrlrange="-0.37 0.37"
              forcerange="-1000 1000"/>
  </actuator>
</mujoco>
