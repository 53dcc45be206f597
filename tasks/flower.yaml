description: Insert a flower into a narrow vase (precise placement).
instruction: put the flower in the vase
instruction_verified: false
time_limit_s: 60
reset: Lay the flower on its mark, stem towards the robot; the vase stands upright on its mark.
success: The flower stands in the vase, stem inside, when the gripper lets go.
