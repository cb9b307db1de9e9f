<?xml version="1.0"?>
<!--
  Two-link planar manipulator of Gao & Er, eq. (25) (after Slotine & Li 1991, sec. 9.1).
  The single source of the arm's geometry and inertia: afnc_torch.TwoLinkArm reads it through
  pytorch-kinematics' URDF parser.

  Paper parameters: m1 = 1 kg, L1 = 1 m, I1 = 0.12 kg m^2, Lc1 = 0.5 m (link 1);
  me = 2 kg, Ie = 0.25 kg m^2, Lce = 0.6 m, delta_e = 30 deg (link 2 with its payload).
  Inertias are centroidal (URDF convention: about the <inertial> origin).

  Both joints turn about +z (angles counter-clockwise, seen from +z). Link 2's centre of mass lies at
  distance Lce from joint 2, at angle -delta_e from link 2's x axis (delta_e measured clockwise):
      xyz = (Lce cos delta_e, -Lce sin delta_e, 0) = (0.519615242270663, -0.3, 0).
  This is the sign for which the paper's M11 = a1 + 2 a3 cos q2 + 2 a4 sin q2 holds
  (the kinetic energy contains cos(q2 - delta_e)).

  The arm is horizontal: no gravity term (as in the paper). Link 2's length L2 = 1 m is not given in the
  paper; it only places the end-effector frame (plots, Cartesian errors) and enters no dynamics.
  ixx and iyy do not enter the planar dynamics; they are set to plausible positive values.
-->
<robot name="two_link_arm">
  <link name="base_link"/>

  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.12" iyz="0" izz="0.12"/>
    </inertial>
  </link>

  <link name="link2">
    <inertial>
      <origin xyz="0.519615242270663 -0.3 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.25" iyz="0" izz="0.25"/>
    </inertial>
  </link>

  <link name="end_effector"/>

  <joint name="joint1" type="continuous">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>

  <joint name="joint2" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>

  <joint name="tool" type="fixed">
    <parent link="link2"/>
    <child link="end_effector"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
