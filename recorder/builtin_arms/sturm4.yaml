description: 4-DOF arm (yaw and three pitch joints) of PowerCube-like modules with five marker cubes, for the control experiment (Table 2).
name: sturm4
base:
  size: [0.20, 0.20, 0.10]
joints:
  - name: base_yaw
    axis: [0, 0, 1]
    limits_deg: [-150, 150]
    link: {name: column, length: 0.16}
  - name: shoulder_pitch
    axis: [0, 1, 0]
    limits_deg: [-110, 110]
    link: {name: upper_arm, length: 0.34}
  - name: elbow_pitch
    axis: [0, 1, 0]
    limits_deg: [-130, 130]
    link: {name: forearm, length: 0.30}
  - name: wrist_pitch
    axis: [0, 1, 0]
    limits_deg: [-120, 120]
    link: {name: hand, length: 0.16}
fiducials:
  - {part: base, link: base, kind: cube, marker_size: 0.09, xyz: [0.06, -0.17, 0.061]}
  - {part: column, link: column, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.06]}
  - {part: upper_arm, link: upper_arm_tip, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.06]}
  - {part: forearm, link: forearm, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.08]}
  - {part: hand, link: hand_tip, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.05]}
camera:
  eye: [1.0, -0.95, 0.85]
  target: [0.0, 0.0, 0.40]
  fov_deg: 55
