<?xml version="1.0"?>
<robot name="two_axis_positioner">
  <link name="world"/>
  <link name="base_link"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="tool0"/>
  <joint name="base_offset" type="fixed">
    <parent link="world"/><child link="base_link"/>
    <origin xyz="2.2 0 1.6" rpy="1.5707963267948966 0 0"/>
  </joint>
  <joint name="j1" type="revolute">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="100" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="100" velocity="1"/>
  </joint>
  <joint name="tool0_joint" type="fixed">
    <parent link="link2"/><child link="tool0"/>
    <origin xyz="0 0 -0.475" rpy="0 0 -1.5707963267948966"/>
  </joint>
</robot>
