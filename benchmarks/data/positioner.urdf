<?xml version="1.0"?>
<!-- Nominal model of the two-axis part positioner of the kinematic_calibration example data
     (tests/data/kinematic_calibration): a tilt axis (joint_1, horizontal) carrying a rotary table
     (joint_2, perpendicular to it, through the same point). The nominal values are the design
     intent: perpendicular, intersecting axes; `pipeline calibrate` refines them. -->
<robot name="positioner">
  <link name="base_link"/>
  <link name="tilt_link"/>
  <link name="table"/>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="tilt_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="100" velocity="1"/>
  </joint>
  <joint name="joint_2" type="continuous">
    <parent link="tilt_link"/>
    <child link="table"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
</robot>
