description: UR5-like 6-DOF arm (the published UR5 DH lengths; shoulder, elbow and wrist_1 axes parallel) with a marker cube per link.
name: ur5
base:
  size: [0.16, 0.16, 0.06]
joints:
  # d1 0.089159, a2 0.425, a3 0.39225, d4 0.10915, d5 0.09465, d6 0.0823 (metres)
  - name: shoulder_pan
    axis: [0, 0, 1]
    limits_deg: [-170, 170]
    link: {name: shoulder, length: 0.089}
  - name: shoulder_lift
    axis: [0, 1, 0]
    limits_deg: [-110, 110]
    link: {name: upper_arm, length: 0.425}
  - name: elbow
    axis: [0, 1, 0]
    limits_deg: [-140, 140]
    link: {name: forearm, length: 0.392}
  - name: wrist_1
    axis: [0, 1, 0]
    limits_deg: [-150, 150]
    offset: [0, 0.109, 0]
    link: {name: wrist_1_link, length: 0.095}
  - name: wrist_2
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: wrist_2_link, length: 0.082, direction: [0, 1, 0]}
  - name: wrist_3
    axis: [0, 1, 0]
    limits_deg: [-170, 170]
    link: {name: tool, length: 0.08, direction: [0, 1, 0]}
fiducials:
  - {part: base, link: base, kind: cube, marker_size: 0.08, xyz: [0.06, -0.15, 0.04]}
  - {part: shoulder, link: shoulder, kind: cube, marker_size: 0.08, xyz: [0, 0, 0.05]}
  - {part: upper_arm, link: upper_arm_tip, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.06]}
  - {part: forearm, link: forearm_tip, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.05]}
  - {part: wrist_1_link, link: wrist_1_link, kind: cube, marker_size: 0.07, xyz: [0, 0, 0.05]}
  - {part: wrist_2_link, link: wrist_2_link, kind: cube, marker_size: 0.07, xyz: [0, 0.05, 0]}
  - {part: tool, link: tool_tip, kind: cube, marker_size: 0.07, xyz: [0.05, 0, 0]}
camera:
  eye: [1.5, -1.4, 1.1]
  target: [0.0, 0.0, 0.45]
  fov_deg: 60
