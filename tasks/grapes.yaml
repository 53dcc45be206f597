description: Pick a bunch of grapes and place it in the bowl (pick-and-place, deformable object).
instruction: put the grapes in the bowl
instruction_verified: false
time_limit_s: 60
reset: Put the grapes on the left mark and the empty bowl on the right mark.
success: The whole bunch rests inside the bowl; nothing dropped on the table.
