description: Press a tabletop push button (contact interaction).
instruction: press the button
instruction_verified: false   # the paper does not give its prompt: check against your finetuning data
time_limit_s: 30
reset: Put the button in the marked square in front of the robot and release it (light off).
success: The button was pressed (light on) and the gripper is clear of it.
