<?xml version="1.0"?>
<!-- Dobot Nova 2 kinematic chain, from Dobot's nova2 URDF (ROS2 V4 package).
     Dobot rounds pi/2 to four decimals; the exact value is used here so forward kinematics
     matches the standard DH model. Inertias are small placeholders (kinematics only:
     the masses are Dobot's, the tensors are not published). Velocity/effort limits are not
     published either: the real limits live in the config (robot.max_velocity_rad_s). -->
<robot name="nova2">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.94"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="Link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="Link2">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.58"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="Link3">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="Link4">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.44"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="Link5">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.57"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="Link6">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.12"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="Link1"/>
    <origin xyz="0 0 0.2234" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="0" velocity="0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="Link1"/>
    <child link="Link2"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 1.5707963267948966 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="0" velocity="0"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="Link2"/>
    <child link="Link3"/>
    <origin xyz="-0.28 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.79" upper="2.79" effort="0" velocity="0"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="Link3"/>
    <child link="Link4"/>
    <origin xyz="-0.22501 0 0.1175" rpy="0 0 -1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="0" velocity="0"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="Link4"/>
    <child link="Link5"/>
    <origin xyz="0 -0.12 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="0" velocity="0"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="Link5"/>
    <child link="Link6"/>
    <origin xyz="0 0.088004 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="0" velocity="0"/>
  </joint>
</robot>
