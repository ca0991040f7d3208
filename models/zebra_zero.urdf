<?xml version="1.0"?>
<!--
  Zebra ZERO (Integrated Motions, Inc.) 6-DoF arm, kinematics only, for Pinocchio.
  Geometry, sources and assumptions: models/README.md.
  Zero configuration: upper arm and forearm horizontal along +x of the base,
  the tool's approach axis (tool_tip z) along +x as well.
-->
<robot name="zebra_zero">
  <link name="base_link"/>

  <!-- waist: about the base z axis, at the base origin -->
  <joint name="waist" type="revolute">
    <parent link="base_link"/>
    <child link="waist_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="20" velocity="1.5"/>
  </joint>
  <link name="waist_link"/>

  <!-- shoulder: pitch, 0.24 m above the base (assumption); positive raises the arm -->
  <joint name="shoulder" type="revolute">
    <parent link="waist_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.24" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.5235987755982988" upper="3.490658503988659" effort="20" velocity="1.5"/>
  </joint>
  <link name="upper_arm"/>

  <!-- elbow: pitch at the end of the upper arm, l1 = 0.2794 m (paper); positive folds the forearm down -->
  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.2794 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5235987755982988" upper="1.7453292519943295" effort="15" velocity="1.5"/>
  </joint>
  <link name="forearm"/>

  <!-- wrist roll: about the forearm axis, at the wrist centre, l2 = 0.2286 m (paper) -->
  <joint name="wrist_roll" type="revolute">
    <parent link="forearm"/>
    <child link="wrist_roll_link"/>
    <origin xyz="0.2286 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="5" velocity="2.0"/>
  </joint>
  <link name="wrist_roll_link"/>

  <!-- wrist pitch: at the wrist centre -->
  <joint name="wrist_pitch" type="revolute">
    <parent link="wrist_roll_link"/>
    <child link="wrist_pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="5" velocity="2.0"/>
  </joint>
  <link name="wrist_pitch_link"/>

  <!-- tool roll: about the flange axis, through the wrist centre -->
  <joint name="tool_roll" type="revolute">
    <parent link="wrist_pitch_link"/>
    <child link="tool_roll_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="5" velocity="2.0"/>
  </joint>
  <link name="tool_roll_link"/>

  <!-- flange: 0.045 m beyond the wrist centre (assumption) -->
  <joint name="flange_joint" type="fixed">
    <parent link="tool_roll_link"/>
    <child link="flange"/>
    <origin xyz="0.045 0 0" rpy="0 0 0"/>
  </joint>
  <link name="flange"/>

  <!-- probe tip: 0.04 m beyond the flange (assumption); z axis = approach direction -->
  <joint name="tool_tip_joint" type="fixed">
    <parent link="flange"/>
    <child link="tool_tip"/>
    <origin xyz="0.04 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
  <link name="tool_tip"/>
</robot>
