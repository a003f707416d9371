description: SO-100-like 5-DOF arm (a small hobby arm; shoulder_lift, elbow_flex and wrist_flex axes parallel) with a marker cube per link.
name: so100
base:
  size: [0.10, 0.10, 0.05]
joints:
  - name: shoulder_pan
    axis: [0, 0, 1]
    limits_deg: [-110, 110]
    link: {name: shoulder, length: 0.05}
  - name: shoulder_lift
    axis: [0, 1, 0]
    limits_deg: [-100, 100]
    link: {name: upper_arm, length: 0.116}
  - name: elbow_flex
    axis: [0, 1, 0]
    limits_deg: [-100, 100]
    link: {name: forearm, length: 0.135}
  - name: wrist_flex
    axis: [0, 1, 0]
    limits_deg: [-100, 100]
    link: {name: wrist, length: 0.06}
  - name: wrist_roll
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: gripper, length: 0.07}
fiducials:
  - {part: base, link: base, kind: cube, marker_size: 0.05, xyz: [0.04, -0.09, 0.03]}
  - {part: shoulder, link: shoulder, kind: cube, marker_size: 0.05, xyz: [0, 0, 0.03]}
  - {part: upper_arm, link: upper_arm_tip, kind: cube, marker_size: 0.05, xyz: [0, 0, 0.03]}
  - {part: forearm, link: forearm_tip, kind: cube, marker_size: 0.05, xyz: [0, 0, 0.03]}
  - {part: wrist, link: wrist, kind: cube, marker_size: 0.045, xyz: [0, 0, 0.03]}
  - {part: gripper, link: gripper_tip, kind: cube, marker_size: 0.045, xyz: [0.035, 0, 0.02]}
camera:
  eye: [0.55, -0.5, 0.45]
  target: [0.0, 0.0, 0.18]
  fov_deg: 60
