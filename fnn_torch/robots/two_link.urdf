<?xml version="1.0"?>
<!-- Planar 2R arm in the vertical y-z plane (gravity -z): the paper's simulation arm.
     Joint axes along +x; at q = 0 both links point along +y (horizontal), positive q raises them.
     Uniform links: l1 = l2 = 0.5 m, m1 = m2 = 1 kg, COM at mid-length,
     inertia about the COM I = m l^2 / 12 = 0.0208333 kg m^2 about x (slender box 0.5 x 0.02 x 0.02 m).
     Closed forms (lc = l/2, I = m l^2/12, c2 = cos q2, s2 = sin q2, g = 9.81):
       M11 = I1 + I2 + m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 c2),  M12 = I2 + m2 (lc2^2 + l1 lc2 c2),  M22 = I2 + m2 lc2^2
       C q_d = [-m2 l1 lc2 s2 (2 qd1 qd2 + qd2^2),  m2 l1 lc2 s2 qd1^2]
       G = [(m1 lc1 + m2 l1) g cos q1 + m2 lc2 g cos(q1 + q2),  m2 lc2 g cos(q1 + q2)] -->
<robot name="two_link">
  <link name="base_link"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.14159265358979" upper="3.14159265358979" effort="30" velocity="10"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0.25 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0208333333333333" ixy="0" ixz="0" iyy="6.66666666666667e-05" iyz="0" izz="0.0208333333333333"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.5 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.14159265358979" upper="3.14159265358979" effort="30" velocity="10"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0.25 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0208333333333333" ixy="0" ixz="0" iyy="6.66666666666667e-05" iyz="0" izz="0.0208333333333333"/>
    </inertial>
  </link>
  <joint name="tool_joint" type="fixed">
    <parent link="link2"/>
    <child link="tool"/>
    <origin xyz="0 0.5 0" rpy="0 0 0"/>
  </joint>
  <link name="tool"/>
</robot>
