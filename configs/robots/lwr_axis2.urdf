<?xml version="1.0"?>
<!-- DLR lightweight robot II, axis 2 testbed (Albu-Schaeffer and Hirzinger, Table 1): one joint about
     the horizontal y axis driving a link with m22 = m l^2 + Ic = 10.277 kg m^2 and g max = m g0 l = 105.1 N m.
     Derived: l = 0.95832 m, m = 11.17954 kg, Ic = 0.01 kg m^2 (Ic an estimate: a slender link).
     Visual geometry: the solid shapes the inertias were estimated from (for Foxglove's 3D panel;
     Pinocchio's dynamics read only the inertials). -->
<robot name="lwr_axis2">
  <link name="base_link">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.2 0.2 0.2"/></geometry>
      <material name="grey"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
  </link>
  <link name="link_1">
    <visual>
      <origin xyz="0.479159 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.04" length="0.958318"/></geometry>
      <material name="aluminium"><color rgba="0.6 0.6 0.65 1"/></material>
    </visual>
    <inertial>
      <origin xyz="0.958318 0 0" rpy="0 0 0"/>
      <mass value="11.179538"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>
    </inertial>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" effort="400" velocity="2.0"/>
  </joint>
</robot>
