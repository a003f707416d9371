<?xml version="1.0"?>
<!-- A UR5 with a Robotiq-2F-85-style parallel gripper, written the way ROS description packages write
     them (ur_description's UR5 joint and link names, frames and published DH kinematics: d1 0.089159,
     a2 -0.425, a3 -0.39225, d4 0.10915, d5 0.09465, d6 0.0823; a gripper whose drive joint is
     finger_joint and whose other knuckles and inner fingers are <mimic> joints with multipliers +-1).
     Cylinders and boxes stand in for the meshes; masses are the UR5's. -->
<robot name="ur5_robotiq">
  <link name="world"/>
  <joint name="world_joint" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.0425" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.085"/></geometry>
      <material name="ur_grey"><color rgba="0.55 0.57 0.6 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.0425" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.085"/></geometry>
    </collision>
    <inertial>
      <mass value="4.0"/>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <inertia ixx="0.00443" ixy="0" ixz="0" iyy="0.00443" iyz="0" izz="0.0072"/>
    </inertial>
  </link>

  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.089159" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="150.0" velocity="3.15"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="shoulder_link">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.12"/></geometry>
      <material name="ur_blue"><color rgba="0.2 0.35 0.6 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0.075 0" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.06" length="0.1"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0.075 0" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.06" length="0.1"/></geometry>
    </collision>
    <inertial>
      <mass value="3.7"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.0103" ixy="0" ixz="0" iyy="0.0103" iyz="0" izz="0.00666"/>
    </inertial>
  </link>

  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0.13585 0" rpy="0 1.57079633 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="150.0" velocity="3.15"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="upper_arm_link">
    <visual>
      <origin xyz="0 0 0.2125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.3"/></geometry>
      <material name="ur_grey"/>
    </visual>
    <visual>
      <origin xyz="0 -0.06 0.425" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.055" length="0.1"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.2125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.3"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.06 0.425" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.055" length="0.1"/></geometry>
    </collision>
    <inertial>
      <mass value="8.393"/>
      <origin xyz="0 0 0.28" rpy="0 0 0"/>
      <inertia ixx="0.2269" ixy="0" ixz="0" iyy="0.2269" iyz="0" izz="0.0151"/>
    </inertial>
  </link>

  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="0 -0.1197 0.425" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="150.0" velocity="3.15"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="forearm_link">
    <visual>
      <origin xyz="0 0 0.196" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.28"/></geometry>
      <material name="ur_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.196" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.28"/></geometry>
    </collision>
    <inertial>
      <mass value="2.275"/>
      <origin xyz="0 0 0.25" rpy="0 0 0"/>
      <inertia ixx="0.0312" ixy="0" ixz="0" iyy="0.0312" iyz="0" izz="0.0041"/>
    </inertial>
  </link>

  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="0 0 0.39225" rpy="0 1.57079633 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="28.0" velocity="3.2"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="wrist_1_link">
    <visual>
      <origin xyz="0 0.02 0" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.04" length="0.09"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0.02 0" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.04" length="0.09"/></geometry>
    </collision>
    <inertial>
      <mass value="1.219"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.00256" ixy="0" ixz="0" iyy="0.00256" iyz="0" izz="0.00219"/>
    </inertial>
  </link>

  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 0.093 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="28.0" velocity="3.2"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="wrist_2_link">
    <visual>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
    </collision>
    <inertial>
      <mass value="1.219"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.00256" ixy="0" ixz="0" iyy="0.00256" iyz="0" izz="0.00219"/>
    </inertial>
  </link>

  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0 0.09465" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="28.0" velocity="3.2"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="wrist_3_link">
    <visual>
      <origin xyz="0 0.055 0" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.045"/></geometry>
      <material name="ur_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0.055 0" rpy="1.57079633 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.045"/></geometry>
    </collision>
    <inertial>
      <mass value="0.1879"/>
      <origin xyz="0 0.0 0" rpy="0 0 0"/>
      <inertia ixx="0.000085" ixy="0" ixz="0" iyy="0.000132" iyz="0" izz="0.000085"/>
    </inertial>
  </link>

  <joint name="ee_fixed_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="ee_link"/>
    <origin xyz="0 0.0823 0" rpy="0 0 1.57079633"/>
  </joint>
  <link name="ee_link">
    <inertial><mass value="0.001"/><origin xyz="0 0 0" rpy="0 0 0"/><inertia ixx="0.000001" ixy="0" ixz="0" iyy="0.000001" iyz="0" izz="0.000001"/></inertial>
  </link>

  <joint name="wrist_3_link-tool0_fixed_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="tool0"/>
    <origin xyz="0 0.0823 0" rpy="-1.57079633 0 0"/>
  </joint>
  <link name="tool0">
    <inertial><mass value="0.001"/><origin xyz="0 0 0" rpy="0 0 0"/><inertia ixx="0.000001" ixy="0" ixz="0" iyy="0.000001" iyz="0" izz="0.000001"/></inertial>
  </link>

  <!-- ROS-Industrial convention: 'base' is base_link rotated to the controller's base frame -->
  <joint name="base_link-base_fixed_joint" type="fixed">
    <parent link="base_link"/>
    <child link="base"/>
    <origin xyz="0 0 0" rpy="0 0 -3.14159265"/>
  </joint>
  <link name="base">
    <inertial><mass value="0.001"/><origin xyz="0 0 0" rpy="0 0 0"/><inertia ixx="0.000001" ixy="0" ixz="0" iyy="0.000001" iyz="0" izz="0.000001"/></inertial>
  </link>

  <!-- the gripper: robotiq_arg2f_85-style links and joints on tool0 -->
  <joint name="robotiq_arg2f_base_joint" type="fixed">
    <parent link="tool0"/>
    <child link="robotiq_arg2f_base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="robotiq_arg2f_base_link">
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.06"/></geometry>
      <material name="robotiq_black"><color rgba="0.12 0.12 0.12 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.06"/></geometry>
    </collision>
    <inertial>
      <mass value="0.22652"/>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <inertia ixx="0.00020" ixy="0" ixz="0" iyy="0.00020" iyz="0" izz="0.00016"/>
    </inertial>
  </link>

  <!-- each side is a parallelogram: knuckles 50 mm long, tilted 0.65 rad outwards when open; the inner
       finger turns back by the knuckle's angle (multiplier -1), so the pads stay parallel: 85 mm apart
       at finger_joint 0, 9 mm at 0.8 -->

  <!-- left side: the drive joint -->

  <joint name="finger_joint" type="revolute">
    <parent link="robotiq_arg2f_base_link"/>
    <child link="left_outer_knuckle"/>
    <origin xyz="0 -0.0306011 0.054904" rpy="0 0 3.14159265"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8" effort="1000" velocity="2.0"/>
  </joint>

  <link name="left_outer_knuckle">
    <visual>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.016 0.01 0.05"/></geometry>
      <material name="robotiq_grey"><color rgba="0.7 0.7 0.7 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.016 0.01 0.05"/></geometry>
    </collision>
    <inertial>
      <mass value="0.0311"/>
      <origin xyz="0 0.01513 0.0199" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="left_outer_finger_joint" type="fixed">
    <parent link="left_outer_knuckle"/>
    <child link="left_outer_finger"/>
    <origin xyz="0 0.03026 0.03981" rpy="0 0 0"/>
  </joint>

  <link name="left_outer_finger">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.016 0.008 0.016"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.016 0.008 0.016"/></geometry>
    </collision>
    <inertial>
      <mass value="0.0273"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="left_inner_knuckle_joint" type="revolute">
    <parent link="robotiq_arg2f_base_link"/>
    <child link="left_inner_knuckle"/>
    <origin xyz="0 -0.0127 0.06142" rpy="0 0 3.14159265"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8757" effort="1000" velocity="2.0"/>
    <mimic joint="finger_joint" multiplier="1" offset="0"/>
  </joint>

  <link name="left_inner_knuckle">
    <visual>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.012 0.006 0.05"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <collision>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.012 0.006 0.05"/></geometry>
    </collision>
    <inertial>
      <mass value="0.011"/>
      <origin xyz="0 0.01513 0.0199" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="left_inner_finger_joint" type="revolute">
    <parent link="left_outer_finger"/>
    <child link="left_inner_finger"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.8757" upper="0" effort="1000" velocity="2.0"/>
    <mimic joint="finger_joint" multiplier="-1" offset="0"/>
  </joint>

  <link name="left_inner_finger">
    <visual>
      <origin xyz="0 -0.0107 0.0225" rpy="0 0 0"/>
      <geometry><box size="0.02 0.0095 0.045"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <collision>
      <origin xyz="0 -0.0107 0.0225" rpy="0 0 0"/>
      <geometry><box size="0.02 0.0095 0.045"/></geometry>
    </collision>
    <inertial>
      <mass value="0.0104"/>
      <origin xyz="0 -0.0107 0.0225" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="left_inner_finger_pad_joint" type="fixed">
    <parent link="left_inner_finger"/>
    <child link="left_inner_finger_pad"/>
    <origin xyz="0 -0.0169 0.035" rpy="0 0 0"/>
  </joint>

  <link name="left_inner_finger_pad">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.022 0.003 0.03"/></geometry>
      <material name="robotiq_pad"><color rgba="0.9 0.9 0.9 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.022 0.003 0.03"/></geometry>
    </collision>
    <inertial>
      <mass value="0.001"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <!-- right side: every joint mimics finger_joint -->

  <joint name="right_outer_knuckle_joint" type="revolute">
    <parent link="robotiq_arg2f_base_link"/>
    <child link="right_outer_knuckle"/>
    <origin xyz="0 0.0306011 0.054904" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8" effort="1000" velocity="2.0"/>
    <mimic joint="finger_joint" multiplier="1" offset="0"/>
  </joint>

  <link name="right_outer_knuckle">
    <visual>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.016 0.01 0.05"/></geometry>
      <material name="robotiq_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.016 0.01 0.05"/></geometry>
    </collision>
    <inertial>
      <mass value="0.0311"/>
      <origin xyz="0 0.01513 0.0199" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="right_outer_finger_joint" type="fixed">
    <parent link="right_outer_knuckle"/>
    <child link="right_outer_finger"/>
    <origin xyz="0 0.03026 0.03981" rpy="0 0 0"/>
  </joint>

  <link name="right_outer_finger">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.016 0.008 0.016"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.016 0.008 0.016"/></geometry>
    </collision>
    <inertial>
      <mass value="0.0273"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="right_inner_knuckle_joint" type="revolute">
    <parent link="robotiq_arg2f_base_link"/>
    <child link="right_inner_knuckle"/>
    <origin xyz="0 0.0127 0.06142" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8757" effort="1000" velocity="2.0"/>
    <mimic joint="finger_joint" multiplier="1" offset="0"/>
  </joint>

  <link name="right_inner_knuckle">
    <visual>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.012 0.006 0.05"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <collision>
      <origin xyz="0 0.01513 0.0199" rpy="-0.65 0 0"/>
      <geometry><box size="0.012 0.006 0.05"/></geometry>
    </collision>
    <inertial>
      <mass value="0.011"/>
      <origin xyz="0 0.01513 0.0199" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="right_inner_finger_joint" type="revolute">
    <parent link="right_outer_finger"/>
    <child link="right_inner_finger"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.8757" upper="0" effort="1000" velocity="2.0"/>
    <mimic joint="finger_joint" multiplier="-1" offset="0"/>
  </joint>

  <link name="right_inner_finger">
    <visual>
      <origin xyz="0 -0.0107 0.0225" rpy="0 0 0"/>
      <geometry><box size="0.02 0.0095 0.045"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <collision>
      <origin xyz="0 -0.0107 0.0225" rpy="0 0 0"/>
      <geometry><box size="0.02 0.0095 0.045"/></geometry>
    </collision>
    <inertial>
      <mass value="0.0104"/>
      <origin xyz="0 -0.0107 0.0225" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>

  <joint name="right_inner_finger_pad_joint" type="fixed">
    <parent link="right_inner_finger"/>
    <child link="right_inner_finger_pad"/>
    <origin xyz="0 -0.0169 0.035" rpy="0 0 0"/>
  </joint>

  <link name="right_inner_finger_pad">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.022 0.003 0.03"/></geometry>
      <material name="robotiq_pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.022 0.003 0.03"/></geometry>
    </collision>
    <inertial>
      <mass value="0.001"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.000005" ixy="0" ixz="0" iyy="0.000005" iyz="0" izz="0.000001"/>
    </inertial>
  </link>
</robot>
