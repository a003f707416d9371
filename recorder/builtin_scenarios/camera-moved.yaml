description: The camera is bumped to a new pose at step 200 - not a body fault; every part appears to move at once.
events:
  - {step: 200, fault: bump, kind: move-camera, translation_m: [0.10, 0.0, -0.30], rotation_deg: [5, 0, 0]}
