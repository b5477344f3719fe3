<!-- Bimanual LEAP hand: two floating mounts, each driven by three world slides (x, y, z) and
     three hinges (yaw about z, pitch about y, roll about x, intrinsic), on which
     leap_bimanual.toml attaches leap_hand_{left,right}.urdf (dex-urdf, unchanged) at its root
     link "base" with the prefixes lh_ / rh_. At zero the hand's base frame is the world's. -->
<mujoco model="leap_bimanual">
  <compiler angle="radian"/>
  <worldbody>
    <body name="lh_mount_base">
      <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
      <joint name="lh_mount_x" type="slide" axis="1 0 0"/>
      <joint name="lh_mount_y" type="slide" axis="0 1 0"/>
      <joint name="lh_mount_z" type="slide" axis="0 0 1"/>
      <body name="lh_mount">
        <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
        <joint name="lh_mount_yaw" type="hinge" axis="0 0 1"/>
        <joint name="lh_mount_pitch" type="hinge" axis="0 1 0"/>
        <joint name="lh_mount_roll" type="hinge" axis="1 0 0"/>
      </body>
    </body>
    <body name="rh_mount_base">
      <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
      <joint name="rh_mount_x" type="slide" axis="1 0 0"/>
      <joint name="rh_mount_y" type="slide" axis="0 1 0"/>
      <joint name="rh_mount_z" type="slide" axis="0 0 1"/>
      <body name="rh_mount">
        <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
        <joint name="rh_mount_yaw" type="hinge" axis="0 0 1"/>
        <joint name="rh_mount_pitch" type="hinge" axis="0 1 0"/>
        <joint name="rh_mount_roll" type="hinge" axis="1 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
