<?xml version="1.0"?>
<!-- KR15/2-class arm. Kinematics: KUKA KR16-2 from ROS-Industrial kuka_experimental
     (kuka_kr16_support/urdf/kr16_2_macro.xacro), the public stand-in for the KR15/2.
     Masses: ESTIMATES (about 94, 47, 35, 23.5 kg for links 1-4, seen without source; wrist and
     flange reduced to 8 and 3 kg since link 4 carries the wrist motors). Inertias: ESTIMATES from
     solid shapes named per link. Joint efforts are link-side motor torque limits (ESTIMATES).
     Visual geometry: the solid shapes the inertias were estimated from (for Foxglove's 3D panel;
     Pinocchio's dynamics read only the inertials). -->
<robot name="kr15_2">
  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.3375" rpy="0 0 0"/>
      <geometry><cylinder radius="0.3" length="0.675"/></geometry>
      <material name="grey"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
  </link>
  <!-- link_1: rotating column, box 0.50x0.45x0.40 m (estimate) -->
  <link name="link_1">
    <visual>
      <origin xyz="0.1 0.0 -0.15" rpy="0 0 0"/>
      <geometry><box size="0.50 0.45 0.40"/></geometry>
      <material name="kuka_orange"><color rgba="0.9 0.45 0.1 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.1 0.0 -0.15" rpy="0 0 0"/>
      <mass value="94.0"/>
      <inertia ixx="2.83958" ixy="0" ixz="0" iyy="3.21167" iyz="0" izz="3.54458"/>
    </inertial>
  </link>
  <!-- link_2: upper arm, cylinder r 0.11 m, length 0.68 m (estimate) -->
  <link name="link_2">
    <visual>
      <origin xyz="0.34 0.0 0.0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.11" length="0.68"/></geometry>
      <material name="kuka_orange"><color rgba="0.9 0.45 0.1 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.34 0.0 0.0" rpy="0 0 0"/>
      <mass value="47.0"/>
      <inertia ixx="0.28435" ixy="0" ixz="0" iyy="1.95324" iyz="0" izz="1.95324"/>
    </inertial>
  </link>
  <!-- link_3: elbow housing, box 0.30x0.25x0.25 m (estimate) -->
  <link name="link_3">
    <visual>
      <origin xyz="0.08 0.0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.30 0.25 0.25"/></geometry>
      <material name="kuka_orange"><color rgba="0.9 0.45 0.1 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.08 0.0 0.03" rpy="0 0 0"/>
      <mass value="35.0"/>
      <inertia ixx="0.36458" ixy="0" ixz="0" iyy="0.44479" iyz="0" izz="0.44479"/>
    </inertial>
  </link>
  <!-- link_4: forearm with the three wrist motors, cylinder r 0.08 m, length 0.60 m (estimate) -->
  <link name="link_4">
    <visual>
      <origin xyz="0.3 0.0 0.0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.08" length="0.60"/></geometry>
      <material name="kuka_orange"><color rgba="0.9 0.45 0.1 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.3 0.0 0.0" rpy="0 0 0"/>
      <mass value="23.5"/>
      <inertia ixx="0.07520" ixy="0" ixz="0" iyy="0.74260" iyz="0" izz="0.74260"/>
    </inertial>
  </link>
  <!-- link_5: wrist, box 0.15x0.12x0.12 m (estimate) -->
  <link name="link_5">
    <visual>
      <origin xyz="0.0 0.0 0.0" rpy="0 0 0"/>
      <geometry><box size="0.15 0.12 0.12"/></geometry>
      <material name="kuka_orange"><color rgba="0.9 0.45 0.1 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0 0 0"/>
      <mass value="8.0"/>
      <inertia ixx="0.01920" ixy="0" ixz="0" iyy="0.02460" iyz="0" izz="0.02460"/>
    </inertial>
  </link>
  <!-- link_6: flange with tool mass, cylinder r 0.05 m (estimate) -->
  <link name="link_6">
    <visual>
      <origin xyz="0.079 0.0 0.0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.05" length="0.158"/></geometry>
      <material name="black"><color rgba="0.2 0.2 0.2 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.1 0.0 0.0" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.00375" ixy="0" ixz="0" iyy="0.00250" iyz="0" izz="0.00250"/>
    </inertial>
  </link>
  <joint name="joint_a1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0.675" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-3.228859" upper="3.228859" effort="1500" velocity="2.722714"/>
  </joint>
  <joint name="joint_a2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0.26 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.705260" upper="0.610865" effort="2000" velocity="2.722714"/>
  </joint>
  <joint name="joint_a3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0.68 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.268928" upper="2.687807" effort="1200" velocity="2.722714"/>
  </joint>
  <joint name="joint_a4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0.67 0 -0.035" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-6.108652" upper="6.108652" effort="300" velocity="5.759587"/>
  </joint>
  <joint name="joint_a5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.268928" upper="2.268928" effort="300" velocity="5.759587"/>
  </joint>
  <joint name="joint_a6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-6.108652" upper="6.108652" effort="150" velocity="10.733775"/>
  </joint>
  <!-- flange: 0.158 m along x after A6 (kuka_experimental) -->
  <link name="flange"/>
  <joint name="joint_a6-flange" type="fixed">
    <parent link="link_6"/>
    <child link="flange"/>
    <origin xyz="0.158 0 0" rpy="0 0 0"/>
  </joint>
</robot>
