<!--
  The room shared by all tasks, included by each task's scene file: floor, light, the fixed
  third-person camera "overview", the physics options (1 ms steps, 20 per 50 Hz control step)
  and the offscreen render settings. The scene builder adds two rails with an xArm7 each.
-->
<mujoco model="mvs_room">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048" offsamples="4"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.78 0.78 0.76" rgb2="0.7 0.7 0.68"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.8" rgb2="0.2 0.22 0.25"
             width="64" height="64"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0.45 -0.3 2.5" dir="0 0.1 -1" directional="true" castshadow="true"
           diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="floor" contype="1" conaffinity="14"
          condim="3" friction="0.8 0.005 0.0001"/>
    <camera name="overview" pos="0.40 -1.05 0.95" fovy="45"
            xyaxes="0.98252 -0.18616 0 0.10814 0.57072 0.81399"/>
  </worldbody>
</mujoco>
