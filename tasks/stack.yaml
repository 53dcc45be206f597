description: Stack the cups (multi-stage manipulation).
instruction: stack the cups
instruction_verified: false
time_limit_s: 90
reset: Place the three cups upside down on their marks, left to right small, medium, large.
success: The three cups form one stable stack when the robot stops.
