# Folds held along one blended move at their speed (robots/plans.py: fold_carry_profile).
plans:
  fold_carry_profile: cruise
