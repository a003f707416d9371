<?xml version="1.0"?>
<!-- An SO-100-like desk arm in primitive geometry, for the recorder's placement tests and
     benchmarks/bench_placement.py: five arm joints (shoulder_pan, shoulder_lift, elbow_flex,
     wrist_flex, wrist_roll) and a jaw (`gripper`), with the link names of the real arm's model
     (wrist_roll's child link is `gripper`). Lengths follow the real arm's (upper arm 0.113 m,
     forearm 0.135 m); links are 3-4 cm wide, so a camera 1.5 m away sees them small. -->
<robot name="so100">
  <material name="body"><color rgba="0.95 0.55 0.15 1"/></material>
  <material name="dark"><color rgba="0.2 0.2 0.2 1"/></material>

  <link name="base">
    <inertial><origin xyz="0 0 0.025"/><mass value="0.5"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.025"/><geometry><box size="0.10 0.08 0.05"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 0 0.025"/><geometry><box size="0.10 0.08 0.05"/></geometry></collision>
  </link>
  <link name="shoulder">
    <inertial><origin xyz="0 0 0.03"/><mass value="0.15"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.03"/><geometry><box size="0.05 0.05 0.06"/></geometry><material name="body"/></visual>
    <collision><origin xyz="0 0 0.03"/><geometry><box size="0.05 0.05 0.06"/></geometry></collision>
  </link>
  <link name="upper_arm">
    <inertial><origin xyz="0 0 0.056"/><mass value="0.12"/><inertia ixx="1.5e-4" iyy="1.5e-4" izz="2e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.056"/><geometry><box size="0.035 0.04 0.113"/></geometry><material name="body"/></visual>
    <collision><origin xyz="0 0 0.062"/><geometry><box size="0.035 0.04 0.09"/></geometry></collision>
  </link>
  <link name="lower_arm">
    <inertial><origin xyz="0.067 0 0"/><mass value="0.1"/><inertia ixx="2e-5" iyy="1.6e-4" izz="1.6e-4" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0.067 0 0"/><geometry><box size="0.135 0.035 0.03"/></geometry><material name="body"/></visual>
    <collision><origin xyz="0.072 0 0"/><geometry><box size="0.11 0.035 0.03"/></geometry></collision>
  </link>
  <link name="wrist">
    <inertial><origin xyz="0.03 0 0"/><mass value="0.05"/><inertia ixx="1e-5" iyy="2e-5" izz="2e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0.03 0 0"/><geometry><box size="0.06 0.035 0.035"/></geometry><material name="body"/></visual>
    <collision><origin xyz="0.034 0 0"/><geometry><box size="0.04 0.035 0.035"/></geometry></collision>
  </link>
  <link name="gripper">
    <inertial><origin xyz="0.04 0 0"/><mass value="0.08"/><inertia ixx="1e-5" iyy="3e-5" izz="3e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0.04 0 0"/><geometry><box size="0.08 0.04 0.03"/></geometry><material name="body"/></visual>
    <collision><origin xyz="0.044 0 0"/><geometry><box size="0.06 0.04 0.03"/></geometry></collision>
  </link>
  <link name="jaw">
    <inertial><origin xyz="0.03 0 0"/><mass value="0.02"/><inertia ixx="1e-6" iyy="5e-6" izz="5e-6" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0.03 0 0"/><geometry><box size="0.06 0.01 0.02"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0.034 0 0"/><geometry><box size="0.04 0.01 0.02"/></geometry></collision>
  </link>

  <joint name="shoulder_pan" type="revolute">
    <parent link="base"/><child link="shoulder"/><origin xyz="0 0 0.05"/><axis xyz="0 0 1"/>
    <limit lower="-1.92" upper="1.92" effort="3" velocity="3"/>
  </joint>
  <joint name="shoulder_lift" type="revolute">
    <parent link="shoulder"/><child link="upper_arm"/><origin xyz="0 0 0.06"/><axis xyz="0 1 0"/>
    <limit lower="-1.75" upper="1.75" effort="3" velocity="3"/>
  </joint>
  <joint name="elbow_flex" type="revolute">
    <parent link="upper_arm"/><child link="lower_arm"/><origin xyz="0 0 0.113"/><axis xyz="0 1 0"/>
    <limit lower="-1.69" upper="1.69" effort="3" velocity="3"/>
  </joint>
  <joint name="wrist_flex" type="revolute">
    <parent link="lower_arm"/><child link="wrist"/><origin xyz="0.135 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.66" upper="1.66" effort="3" velocity="3"/>
  </joint>
  <joint name="wrist_roll" type="revolute">
    <parent link="wrist"/><child link="gripper"/><origin xyz="0.06 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2.74" upper="2.84" effort="3" velocity="3"/>
  </joint>
  <joint name="gripper" type="revolute">
    <parent link="gripper"/><child link="jaw"/><origin xyz="0.04 0.015 0"/><axis xyz="0 0 1"/>
    <limit lower="-0.17" upper="1.75" effort="3" velocity="3"/>
  </joint>
</robot>
