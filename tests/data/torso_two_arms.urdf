<?xml version="1.0"?>
<!-- A two-arm torso: a yaw and a pitch joint in the waist, then two five-joint arms (shoulder
     pitch, roll and yaw, elbow, wrist), each ending in a hand with a marker. Written the way ROS
     description packages write it: fixed frames for the hands' markers, limits on every joint. -->
<robot name="torso_two_arms">
  <link name="base_link"/>
  <link name="waist"/>
  <link name="chest"/>
  <joint name="torso_yaw" type="revolute">
    <parent link="base_link"/><child link="waist"/>
    <origin xyz="0 0 0.8" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.0" upper="1.0" effort="100" velocity="1"/>
  </joint>
  <joint name="torso_pitch" type="revolute">
    <parent link="waist"/><child link="chest"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.4" upper="0.6" effort="100" velocity="1"/>
  </joint>

  <link name="l_shoulder"/>
  <link name="l_upper_arm"/>
  <link name="l_arm_twist"/>
  <link name="l_forearm"/>
  <link name="l_wrist"/>
  <link name="l_hand_marker"/>
  <joint name="l_shoulder_pitch" type="revolute">
    <parent link="chest"/><child link="l_shoulder"/>
    <origin xyz="0.02 0.2 0.35" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="50" velocity="1"/>
  </joint>
  <joint name="l_shoulder_roll" type="revolute">
    <parent link="l_shoulder"/><child link="l_upper_arm"/>
    <origin xyz="0 0.04 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.3" upper="1.5" effort="50" velocity="1"/>
  </joint>
  <joint name="l_shoulder_yaw" type="revolute">
    <parent link="l_upper_arm"/><child link="l_arm_twist"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.2" upper="1.2" effort="50" velocity="1"/>
  </joint>
  <joint name="l_elbow" type="revolute">
    <parent link="l_arm_twist"/><child link="l_forearm"/>
    <origin xyz="0.015 0 -0.14" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.8" upper="0.0" effort="30" velocity="1"/>
  </joint>
  <joint name="l_wrist_yaw" type="revolute">
    <parent link="l_forearm"/><child link="l_wrist"/>
    <origin xyz="0 0 -0.24" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="1"/>
  </joint>
  <joint name="l_hand_marker_joint" type="fixed">
    <parent link="l_wrist"/><child link="l_hand_marker"/>
    <origin xyz="0.03 0.01 -0.09" rpy="0 0 0"/>
  </joint>

  <link name="r_shoulder"/>
  <link name="r_upper_arm"/>
  <link name="r_arm_twist"/>
  <link name="r_forearm"/>
  <link name="r_wrist"/>
  <link name="r_hand_marker"/>
  <joint name="r_shoulder_pitch" type="revolute">
    <parent link="chest"/><child link="r_shoulder"/>
    <origin xyz="0.02 -0.2 0.35" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="50" velocity="1"/>
  </joint>
  <joint name="r_shoulder_roll" type="revolute">
    <parent link="r_shoulder"/><child link="r_upper_arm"/>
    <origin xyz="0 -0.04 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1.5" upper="0.3" effort="50" velocity="1"/>
  </joint>
  <joint name="r_shoulder_yaw" type="revolute">
    <parent link="r_upper_arm"/><child link="r_arm_twist"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.2" upper="1.2" effort="50" velocity="1"/>
  </joint>
  <joint name="r_elbow" type="revolute">
    <parent link="r_arm_twist"/><child link="r_forearm"/>
    <origin xyz="0.015 0 -0.14" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.8" upper="0.0" effort="30" velocity="1"/>
  </joint>
  <joint name="r_wrist_yaw" type="revolute">
    <parent link="r_forearm"/><child link="r_wrist"/>
    <origin xyz="0 0 -0.24" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="1"/>
  </joint>
  <joint name="r_hand_marker_joint" type="fixed">
    <parent link="r_wrist"/><child link="r_hand_marker"/>
    <origin xyz="0.03 -0.01 -0.09" rpy="0 0 0"/>
  </joint>
</robot>
