<!--
  Microwave scene: the room (scene.xml), a kitchen counter whose top is 1.6 m above the floor
  (the scene builder stands both rails on it, Layout.rail_height = 1.6) and a microwave oven
  on the counter. The oven is a hollow box of primitive plates with a control panel on its
  right; its door hangs on a vertical hinge at the front-left edge (range [-2.094, 0] rad,
  negative = open, with damping and friction) and carries a horizontal bar handle near its free
  edge. The site "handle" is the grasp frame: its z axis points into the door, its x axis is
  vertical (the gripper closes on the bar from above and below). Reset moves the oven along
  the counter and sets the door's start angle. Numbers: README.md.
-->
<mujoco model="mvs_microwave">
  <include file="scene.xml"/>

  <default>
    <default class="oven">
      <geom type="box" contype="1" conaffinity="14" condim="3" friction="0.8 0.005 0.0001"
            rgba="0.86 0.86 0.84 1"/>
    </default>
    <default class="door">
      <geom type="box" contype="8" conaffinity="15" condim="3" friction="0.8 0.005 0.0001"
            rgba="0.16 0.17 0.19 1"/>
    </default>
    <default class="look">
      <geom type="box" contype="0" conaffinity="0" mass="0"/>
    </default>
  </default>

  <asset>
    <material name="counter" rgba="0.55 0.42 0.3 1" specular="0.2"/>
    <material name="worktop" rgba="0.82 0.8 0.76 1" specular="0.3"/>
    <material name="steel" rgba="0.75 0.76 0.78 1" specular="0.6" shininess="0.6"/>
  </asset>

  <worldbody>
    <!-- The counter: a cabinet block, its top surface at z = 1.6 m, under both rails. -->
    <body name="counter" pos="0.45 0.05 0">
      <geom name="counter" type="box" size="0.7 0.65 0.785" pos="0 0 0.785" material="counter"
            contype="1" conaffinity="14"/>
      <geom name="worktop" type="box" size="0.72 0.67 0.0075" pos="0 0 1.5925"
            material="worktop" contype="1" conaffinity="14" condim="3"
            friction="0.8 0.005 0.0001"/>
    </body>

    <!-- The oven; its frame is the centre of its bottom face (reset sets body_pos). Outer
         size 0.50 x 0.38 x 0.31 m (x, y, z); front face at y = -0.18, door in front of it. -->
    <body name="oven" pos="0.45 0.23 1.6" childclass="oven">
      <geom name="oven_bottom" size="0.25 0.18 0.01" pos="0 0 0.01"/>
      <geom name="oven_top" size="0.25 0.18 0.01" pos="0 0 0.30"/>
      <geom name="oven_left" size="0.01 0.18 0.135" pos="-0.24 0 0.155"/>
      <geom name="oven_back" size="0.25 0.01 0.135" pos="0 0.17 0.155"/>
      <!-- Control panel on the right, the cavity's right wall. -->
      <geom name="oven_panel" size="0.07 0.18 0.135" pos="0.18 0 0.155"/>
      <geom name="panel_display" class="look" size="0.045 0.002 0.015" pos="0.18 -0.181 0.25"
            rgba="0.1 0.3 0.25 1"/>
      <geom name="panel_dial" class="look" type="cylinder" size="0.025 0.004"
            pos="0.18 -0.183 0.15" quat="0.7071068 0.7071068 0 0" rgba="0.3 0.3 0.32 1"/>
      <geom name="cavity" class="look" size="0.17 0.001 0.125" pos="-0.06 0.159 0.155"
            rgba="0.95 0.93 0.85 1"/>

      <!-- The door: its frame sits on the hinge line (front-left edge, 0.02 m in front of the
           oven's front face); the panel spans x in [0, 0.36] of it. -->
      <body name="door" pos="-0.25 -0.20 0" childclass="door">
        <joint name="door_hinge" type="hinge" axis="0 0 1" range="-2.094 0" damping="0.3"
               frictionloss="0.2" armature="0.005"/>
        <geom name="door_panel" size="0.18 0.01 0.13" pos="0.18 0.01 0.155" mass="0.9"/>
        <geom name="door_window" class="look" size="0.12 0.001 0.08" pos="0.15 -0.0005 0.155"
              rgba="0.05 0.06 0.08 1"/>
        <!-- Bar handle near the free edge, 0.045 m in front of the panel, on two posts. -->
        <geom name="handle_post_left" size="0.008 0.0175 0.008" pos="0.265 -0.0175 0.155"
              mass="0.02" material="steel"/>
        <geom name="handle_post_right" size="0.008 0.0175 0.008" pos="0.345 -0.0175 0.155"
              mass="0.02" material="steel"/>
        <geom name="handle" type="capsule" size="0.013" fromto="0.262 -0.045 0.155 0.348 -0.045 0.155"
              mass="0.06" material="steel"/>
        <site name="handle" pos="0.305 -0.045 0.155" xyaxes="0 0 1 1 0 0" group="4"
              size="0.005"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- The door hangs on the oven: its joint limit, not contacts, closes it. -->
    <exclude body1="oven" body2="door"/>
  </contact>
</mujoco>
