description: The paper's Scenario 1 in four blocks of 100 steps - healthy, end-effector joint blocked, repaired, blocked again at the same angle.
events:
  - {step: 100, fault: blocked, kind: block-joint, joint: end-effector}
  - {step: 200, repair: blocked}
  - {step: 300, fault: blocked}
