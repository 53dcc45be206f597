description: "Tidy up: move the scattered objects into the box (object rearrangement)."
instruction: tidy up the table
instruction_verified: false
time_limit_s: 90
reset: Scatter the three objects in the marked area; the open box stands on its mark.
success: All three objects are inside the box.
