# Two-arm pick&places (the folds) lift, carry and lower at 1/240 s; release at 1/480 s.
dual_pick_place_coarse_phases: [lift, carry, lower]
