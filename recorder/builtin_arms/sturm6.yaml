description: 6-DOF arm of PowerCube-like modules with seven marker cubes, like the real robot of Sturm et al. (Fig. 1).
name: sturm6
base:
  size: [0.20, 0.20, 0.10]
joints:
  - name: shoulder_yaw
    axis: [0, 0, 1]
    limits_deg: [-150, 150]
    link: {name: column, length: 0.14}
  - name: shoulder_pitch
    axis: [0, 1, 0]
    limits_deg: [-110, 110]
    link: {name: upper_arm, length: 0.32}
  - name: elbow_pitch
    axis: [0, 1, 0]
    limits_deg: [-125, 125]
    link: {name: forearm, length: 0.26}
  - name: wrist_roll
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: wrist, length: 0.12}
  - name: wrist_pitch
    axis: [0, 1, 0]
    limits_deg: [-115, 115]
    link: {name: hand, length: 0.12}
  - name: tool_roll
    axis: [0, 0, 1]
    limits_deg: [-160, 160]
    link: {name: tool, length: 0.12}
fiducials:
  - {part: base, link: base, kind: cube, marker_size: 0.09, xyz: [0.06, -0.17, 0.061]}
  - {part: column, link: column, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.06]}
  - {part: upper_arm, link: upper_arm_tip, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.06]}
  - {part: forearm, link: forearm, kind: cube, marker_size: 0.09, xyz: [0, 0, 0.08]}
  - {part: wrist, link: wrist, kind: cube, marker_size: 0.075, xyz: [0, 0, 0.05]}
  - {part: hand, link: hand, kind: cube, marker_size: 0.075, xyz: [0, 0, 0.05]}
  - {part: tool, link: tool_tip, kind: cube, marker_size: 0.075, xyz: [0.07, 0, 0.04]}
camera:
  # the paper's 1280x960: markers twice as many pixels across as at 640x480, where they broke the 30 px
  # rule and poses from a single marker erred by tens of mm along the line of sight (benchmarks/bench_camera.py)
  width: 1280
  height: 960
  eye: [1.05, -1.0, 0.9]
  target: [0.0, 0.0, 0.42]
  fov_deg: 58
