# The funnel's own actions quicker (session 27, measured side by side on the folding table
# against the defaults): the fling lifts at 1.0 m/s (default 0.6), and a one-arm
# pick&place holds the cloth in one cruising move, as the folds do (default smooth).
plans:
  lift_speed: 1.0
  pick_place_carry_profile: cruise
