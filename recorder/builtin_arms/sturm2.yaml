description: 2-DOF planar arm with five observed body parts (trunk, shoulder, upper arm, lower arm, gripper), as in Fig. 4 of Sturm et al.
name: sturm2
base:
  size: [0.16, 0.12, 0.30]
joints:
  - name: shoulder
    axis: [0, 1, 0]
    limits_deg: [-100, 100]
    link: {name: upper_arm, length: 0.34}
  - name: elbow
    axis: [0, 1, 0]
    limits_deg: [-125, 125]
    link: {name: lower_arm, length: 0.30}
# flat markers facing the camera (marker z axis along -y)
fiducials:
  - {part: trunk, link: base, kind: marker, marker_size: 0.09, xyz: [0, -0.062, 0.08], rpy_deg: [90, 0, 0]}
  - {part: shoulder, link: base, kind: marker, marker_size: 0.09, xyz: [0, -0.062, 0.22], rpy_deg: [90, 0, 0]}
  - {part: upper_arm, link: upper_arm_tip, kind: marker, marker_size: 0.09, xyz: [0, -0.045, 0.05], rpy_deg: [90, 0, 0]}
  - {part: lower_arm, link: lower_arm, kind: marker, marker_size: 0.09, xyz: [0, -0.045, 0.09], rpy_deg: [90, 0, 0]}
  - {part: gripper, link: lower_arm_tip, kind: marker, marker_size: 0.09, xyz: [0, -0.045, 0.09], rpy_deg: [90, 0, 0]}
camera:
  eye: [0.0, -1.35, 0.45]
  target: [0.0, 0.0, 0.45]
  fov_deg: 52
