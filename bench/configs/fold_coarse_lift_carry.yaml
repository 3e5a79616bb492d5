# Two-arm pick&places (the folds) lift and carry at 1/240 s; lower and release at 1/480 s.
dual_pick_place_coarse_phases: [lift, carry]
