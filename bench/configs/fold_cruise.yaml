# Folds held along one blended move at their speed (robots/plans.py: fold_carry_profile;
# the default since session 23).
plans:
  fold_carry_profile: cruise
