description: 7-DOF arm with ten observed body parts (two on the base, two on the tool), like the simulated arm of Fig. 2 of Sturm et al.
name: sturm7
base:
  size: [0.20, 0.20, 0.16]
joints:
  - name: a1_yaw
    axis: [0, 0, 1]
    limits_deg: [-150, 150]
    link: {name: column, length: 0.14}
  - name: a2_pitch
    axis: [0, 1, 0]
    limits_deg: [-120, 120]
    link: {name: upper_arm, length: 0.18}
  - name: a3_roll
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: upper_arm2, length: 0.16}
  - name: a4_pitch
    axis: [0, 1, 0]
    limits_deg: [-120, 120]
    link: {name: forearm, length: 0.16}
  - name: a5_roll
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: forearm2, length: 0.14}
  - name: a6_pitch
    axis: [0, 1, 0]
    limits_deg: [-115, 115]
    link: {name: hand, length: 0.12}
  - name: a7_roll
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: tool, length: 0.20}
fiducials:
  - {part: base, link: base, kind: cube, marker_size: 0.09, xyz: [0.06, -0.17, 0.061]}
  - {part: base_plate, link: base, kind: marker, marker_size: 0.09, xyz: [0.1005, 0.0, 0.08], rpy_deg: [90, 0, 90]}
  - {part: column, link: column, kind: cube, marker_size: 0.08, xyz: [0, 0, 0.06]}
  - {part: upper_arm, link: upper_arm, kind: cube, marker_size: 0.08, xyz: [0, 0, 0.07]}
  - {part: upper_arm2, link: upper_arm2, kind: cube, marker_size: 0.08, xyz: [0, 0, 0.06]}
  - {part: forearm, link: forearm, kind: cube, marker_size: 0.075, xyz: [0, 0, 0.06]}
  - {part: forearm2, link: forearm2, kind: cube, marker_size: 0.075, xyz: [0, 0, 0.05]}
  - {part: hand, link: hand, kind: cube, marker_size: 0.07, xyz: [0, 0, 0.05]}
  - {part: tool, link: tool, kind: cube, marker_size: 0.07, xyz: [0.07, 0, 0.05]}
  - {part: tool_tip, link: tool_tip, kind: marker, marker_size: 0.07, xyz: [0, -0.0405, 0.06], rpy_deg: [90, 0, 0]}
camera:
  eye: [1.1, -1.05, 0.95]
  target: [0.0, 0.0, 0.45]
  fov_deg: 58
