<?xml version="1.0"?>
<!-- A second, differently shaped serial arm for tests: SCARA with a prismatic lift and a
     3-axis wrist. Tool tip z axis points down at the zero configuration. -->
<robot name="scara6">
  <link name="base"/>
  <joint name="base_yaw" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="10" velocity="2"/>
  </joint>
  <link name="l1"/>
  <joint name="lift" type="prismatic">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="0.3" effort="10" velocity="0.5"/>
  </joint>
  <link name="l2"/>
  <joint name="arm_yaw" type="revolute">
    <parent link="l2"/><child link="l3"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="2"/>
  </joint>
  <link name="l3"/>
  <joint name="wrist_a" type="revolute">
    <parent link="l3"/><child link="l4"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="5" velocity="2"/>
  </joint>
  <link name="l4"/>
  <joint name="wrist_b" type="revolute">
    <parent link="l4"/><child link="l5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1.5" upper="1.5" effort="5" velocity="2"/>
  </joint>
  <link name="l5"/>
  <joint name="flange_roll" type="revolute">
    <parent link="l5"/><child link="l6"/>
    <origin xyz="0 0 -0.05" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="5" velocity="2"/>
  </joint>
  <link name="l6"/>
  <joint name="probe" type="fixed">
    <parent link="l6"/><child link="probe_tip"/>
    <origin xyz="0 0 -0.1" rpy="3.141592653589793 0 0"/>
  </joint>
  <link name="probe_tip"/>
</robot>
