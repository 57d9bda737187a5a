<?xml version="1.0"?>
<!--
  diffbot: the sim bridge's default base. A 0.30 x 0.22 m differential-drive chassis on two
  driven wheels (radius 0.05 m, track 0.26 m) and two frictionless casters; footprint radius
  0.19 m. Wheels and casters collide as spheres (cheap, stable sphere-plane contacts); the base
  link frame is at axle height and its centre of mass, so the reported pose is the base centre.
-->
<robot name="diffbot">
  <material name="body"><color rgba="0.15 0.45 0.85 1"/></material>
  <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material>
  <link name="base_link">
    <inertial>
      <mass value="2.0"/>
      <inertia ixx="0.0092" ixy="0" ixz="0" iyy="0.016" iyz="0" izz="0.023"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04"/>
      <geometry><box size="0.30 0.22 0.08"/></geometry>
      <material name="body"/>
    </visual>
    <visual>
      <origin xyz="0.12 0 0.085"/>
      <geometry><box size="0.04 0.08 0.01"/></geometry>
      <material name="tyre"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04"/>
      <geometry><box size="0.30 0.22 0.08"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.11 0 -0.023"/>
      <geometry><sphere radius="0.025"/></geometry>
    </collision>
    <collision>
      <origin xyz="-0.11 0 -0.023"/>
      <geometry><sphere radius="0.025"/></geometry>
    </collision>
  </link>
  <link name="left_wheel">
    <inertial>
      <mass value="0.2"/>
      <inertia ixx="0.00014" ixy="0" ixz="0" iyy="0.00025" iyz="0" izz="0.00014"/>
    </inertial>
    <visual>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.05" length="0.03"/></geometry>
      <material name="tyre"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.05"/></geometry>
    </collision>
  </link>
  <link name="right_wheel">
    <inertial>
      <mass value="0.2"/>
      <inertia ixx="0.00014" ixy="0" ixz="0" iyy="0.00025" iyz="0" izz="0.00014"/>
    </inertial>
    <visual>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.05" length="0.03"/></geometry>
      <material name="tyre"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.05"/></geometry>
    </collision>
  </link>
  <joint name="left_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="left_wheel"/>
    <origin xyz="0 0.13 0"/>
    <axis xyz="0 1 0"/>
  </joint>
  <joint name="right_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="right_wheel"/>
    <origin xyz="0 -0.13 0"/>
    <axis xyz="0 1 0"/>
  </joint>
</robot>
