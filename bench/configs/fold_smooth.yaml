# Folds lift, carry and lower as three moves from rest to rest (the default until session 23).
plans:
  fold_carry_profile: smooth
