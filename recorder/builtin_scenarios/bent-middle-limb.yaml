description: The middle limb is bent by 45 degrees at step 100 and stays bent (the control experiment, Table 2).
events:
  - {step: 100, fault: bent, kind: deform-link, link: middle, bend_deg: 45}
