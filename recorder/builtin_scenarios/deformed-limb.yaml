description: The paper's Scenario 2 in four blocks of 100 steps - healthy, end-effector limb (tool) displaced in length and orientation, repaired, displaced again.
events:
  - {step: 100, fault: displaced, kind: deform-link, link: end-effector, bend_deg: 60, stretch_m: 0.12}
  - {step: 200, repair: displaced}
  - {step: 300, fault: displaced}
