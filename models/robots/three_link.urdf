<?xml version="1.0"?>
<!--
  A small vertical three-link arm (written for afnc-torch's tests and docs/robots.md, issue 22): three
  revolute joints about y, links along z (upright at q = 0, where gravity pulls the arm over), lengths
  0.4, 0.3, 0.2 m, masses 2.0, 1.5, 0.5 kg (uniform rods). Limits: +-2.5 rad, 3 rad/s, 60 / 30 / 10 N m.
-->
<robot name="three_link_arm">
  <link name="base_link"/>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.2" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0277" ixy="0" ixz="0" iyy="0.0277" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.0115" ixy="0" ixz="0" iyy="0.0115" iyz="0" izz="0.0008"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0017" ixy="0" ixz="0" iyy="0.0017" iyz="0" izz="0.0002"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" velocity="3.0" effort="60.0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" velocity="3.0" effort="30.0"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" velocity="3.0" effort="10.0"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
  </joint>
</robot>
