<?xml version="1.0"?>
<!-- The SISO servo of eq. 9-14 (Table 2): one revolute joint about the horizontal x axis,
     inertia about the axis J = 0.149 kg m^2. The link is balanced (COM on the axis), so gravity
     acts only through a payload at the tool, 0.25 m along +y (the "payload arm"). -->
<robot name="one_link">
  <link name="base_link"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.14159265358979" upper="3.14159265358979" effort="9.6" velocity="10"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.149" ixy="0" ixz="0" iyy="0.0745" iyz="0" izz="0.0745"/>
    </inertial>
  </link>
  <joint name="tool_joint" type="fixed">
    <parent link="link1"/>
    <child link="tool"/>
    <origin xyz="0 0.25 0" rpy="0 0 0"/>
  </joint>
  <link name="tool"/>
</robot>
