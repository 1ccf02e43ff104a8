<!--
  Simplified xArm gripper: a housing on the flange and two fingers on coupled slide joints
  (one opening command drives both finger servos). Opening 0 to 0.085 m as on the real gripper.
  The TCP site sits 0.172 m along the flange z axis, midway between the finger pads.
  Numbers: README.md.
-->
<mujoco model="xarm_gripper">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="gripper">
      <geom type="box" contype="2" conaffinity="9" condim="3" friction="0.8 0.005 0.0001"
            rgba="0.2 0.2 0.22 1"/>
      <default class="finger">
        <joint type="slide" range="0 0.0425" armature="0.01" damping="2"/>
        <position kp="800" kv="10" ctrlrange="0 0.0425" forcerange="-25 25"/>
      </default>
      <default class="pad">
        <!-- High friction with torsional and rolling terms (condim 6) so a 0.1 kg cube lifts
             without slipping or spinning between the pads. -->
        <geom condim="6" friction="1.5 0.02 0.0005" solref="0.005 1" solimp="0.95 0.99 0.001"
              priority="1" rgba="0.85 0.35 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="hand" childclass="gripper" gravcomp="1">
      <geom name="housing" size="0.05 0.03 0.045" pos="0 0 0.045" mass="0.54156"/>
      <site name="tcp" pos="0 0 0.172" group="4" size="0.005" rgba="1 0 0 1"/>
      <body name="left_finger" gravcomp="1">
        <joint name="left_finger" class="finger" axis="1 0 0"/>
        <geom name="left_link" size="0.006 0.012 0.045" pos="0.016 0 0.13" mass="0.05"/>
        <geom name="left_pad" class="pad" size="0.005 0.012 0.02" pos="0.005 0 0.172" mass="0.01"/>
      </body>
      <body name="right_finger" gravcomp="1">
        <joint name="right_finger" class="finger" axis="-1 0 0"/>
        <geom name="right_link" size="0.006 0.012 0.045" pos="-0.016 0 0.13" mass="0.05"/>
        <geom name="right_pad" class="pad" size="0.005 0.012 0.02" pos="-0.005 0 0.172"
              mass="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="left_finger" joint="left_finger" class="finger"/>
    <position name="right_finger" joint="right_finger" class="finger"/>
  </actuator>
</mujoco>
