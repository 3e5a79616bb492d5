# The funnel's own actions quicker: the fling lifts at 1.0 m/s (default 0.6), and a one-arm
# pick&place holds the cloth in one cruising move, as the folds do (default smooth). Session
# 27: fewer physics steps an action but more actions a funnel, the fold rate unchanged
# within the noise; its wall time against the defaults is not yet measured side by side
# (README "Fold speed and the default run's time"), so it is not the default.
plans:
  lift_speed: 1.0
  pick_place_carry_profile: cruise
