<!--
  RealSense D435-like camera on a bracket. The optical centre sits at (0.07, 0, 0.05) in the
  flange frame with the optical axis along the flange +z. A MuJoCo camera looks along its own
  -z axis, so the camera frame is the flange frame turned half a turn about x (quat 0 1 0 0):
  camera -z = flange +z, camera x = flange x. The site "optics" has the camera's frame and is
  what the IK controls. Numbers: README.md.
-->
<mujoco model="camera_mount">
  <compiler angle="radian" autolimits="true"/>

  <worldbody>
    <body name="camera_mount" gravcomp="1">
      <geom name="bracket" type="box" size="0.04 0.02 0.019" pos="0.03 0 0.019" mass="0.1"
            contype="4" conaffinity="11" rgba="0.3 0.3 0.32 1"/>
      <geom name="d435" type="box" size="0.045 0.0125 0.0125" pos="0.07 0 0.0375" mass="0.072"
            contype="4" conaffinity="11" rgba="0.12 0.12 0.13 1"/>
      <camera name="viewpoint" pos="0.07 0 0.05" quat="0 1 0 0" fovy="57"/>
      <site name="optics" pos="0.07 0 0.05" quat="0 1 0 0" group="4" size="0.004"/>
    </body>
  </worldbody>
</mujoco>
