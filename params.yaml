scenarios:
  - babble
  - blocked-joint
  - deformed-limb
record:
  arm: sturm6
  steps: 400
  seed: 0
