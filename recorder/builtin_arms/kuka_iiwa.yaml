description: The KUKA LBR iiwa 7-DOF model shipped with PyBullet (pybullet_data), with five marker cubes on brackets placed by this file.
name: kuka_iiwa
urdf: pybullet_data:kuka_iiwa/model.urdf
# neighbouring observed parts are at most two joints apart
fiducials:
  - {part: base, link: lbr_iiwa_link_0, kind: cube, marker_size: 0.09, xyz: [0.14, -0.16, 0.061]}
  - {part: upper_arm, link: lbr_iiwa_link_2, kind: cube, marker_size: 0.09, xyz: [0.13, 0.10, 0]}
  - {part: forearm, link: lbr_iiwa_link_4, kind: cube, marker_size: 0.09, xyz: [0.13, 0.09, 0]}
  - {part: wrist, link: lbr_iiwa_link_6, kind: cube, marker_size: 0.08, xyz: [0.12, 0.02, 0]}
  - {part: tool, link: lbr_iiwa_link_7, kind: cube, marker_size: 0.08, xyz: [0.0, 0, 0.11]}
camera:
  eye: [1.3, -1.2, 1.1]
  target: [0.0, 0.0, 0.55]
  fov_deg: 60
