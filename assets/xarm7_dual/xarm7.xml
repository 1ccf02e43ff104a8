<!--
  UFactory xArm7, mesh-free: capsules and cylinders on the published kinematic chain.
  Used twice (gripper arm and camera arm) by MjSpec.attach with name prefixes; never copied.
  The frame of every body and every number is explained in README.md.
  Tools attach at the site "flange" (origin of link7, z out of the flange).
-->
<mujoco model="xarm7">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="xarm7">
      <joint type="hinge" axis="0 0 1" armature="0.1" range="-6.28319 6.28319"/>
      <!-- Collision bits: contype 2 = "an arm"; conaffinity 1 (world) | 8 (objects).
           The scene builder gives the camera arm contype 4 and each arm the other arm's bit, so
           the two arms collide with each other but an arm never with itself. -->
      <geom type="capsule" contype="2" conaffinity="9" rgba="0.92 0.92 0.94 1"
            condim="3" friction="0.8 0.005 0.0001"/>
      <position ctrlrange="-6.28319 6.28319"/>
      <default class="size1">
        <joint damping="10"/>
        <position kp="1500" kv="150" forcerange="-50 50"/>
      </default>
      <default class="size2">
        <joint damping="5"/>
        <position kp="1000" kv="100" forcerange="-30 30"/>
      </default>
      <default class="size3">
        <joint damping="2"/>
        <position kp="800" kv="80" forcerange="-20 20"/>
      </default>
      <default class="shell">
        <!-- Visual-only housing (no collision): the base never leaves its carriage. -->
        <geom type="cylinder" contype="0" conaffinity="0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link_base" childclass="xarm7" gravcomp="1">
      <geom class="shell" size="0.065 0.065" pos="0 0 0.065" mass="0.88556"/>
      <body name="link1" pos="0 0 0.267" gravcomp="1">
        <joint name="joint1" class="size1"/>
        <geom size="0.06" fromto="0 0 -0.13 0 0 0" mass="2.382"/>
        <body name="link2" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
          <joint name="joint2" class="size1" range="-2.059 2.0944"/>
          <geom size="0.05" fromto="0 0 0 0 -0.293 0" mass="1.869"/>
          <body name="link3" pos="0 -0.293 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
            <joint name="joint3" class="size2"/>
            <geom size="0.045" fromto="0 0 0 0.0525 0 0" mass="1.6383"/>
            <body name="link4" pos="0.0525 0 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
              <joint name="joint4" class="size2" range="-0.19198 3.927"/>
              <geom size="0.042" fromto="0 0 0 0.0775 -0.3425 0" mass="1.7269"/>
              <body name="link5" pos="0.0775 -0.3425 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                <joint name="joint5" class="size2"/>
                <geom size="0.04" fromto="0 0 -0.06 0 0 0" mass="1.3203"/>
                <body name="link6" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                  <joint name="joint6" class="size3" range="-1.69297 3.14159"/>
                  <geom size="0.038" fromto="0 0 0 0.076 0.097 0" mass="1.325"/>
                  <body name="link7" pos="0.076 0.097 0" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
                    <joint name="joint7" class="size3"/>
                    <geom type="cylinder" size="0.04 0.015" pos="0 0 -0.015" mass="0.17"
                          rgba="0.5 0.5 0.52 1"/>
                    <site name="flange" group="4" size="0.005"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="joint1" joint="joint1" class="size1"/>
    <position name="joint2" joint="joint2" class="size1" ctrlrange="-2.059 2.0944"/>
    <position name="joint3" joint="joint3" class="size2"/>
    <position name="joint4" joint="joint4" class="size2" ctrlrange="-0.19198 3.927"/>
    <position name="joint5" joint="joint5" class="size2"/>
    <position name="joint6" joint="joint6" class="size3" ctrlrange="-1.69297 3.14159"/>
    <position name="joint7" joint="joint7" class="size3"/>
  </actuator>
</mujoco>
