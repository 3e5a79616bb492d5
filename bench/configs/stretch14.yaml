# The cloth-fault monitor's stretch limit at 14x (default 12x): FaultLimits says normal
# stretch reaches 8.5x (a fold carrying the top half) and blow-ups run 13x to thousands,
# and three of session 27's ten fold-table failures were "blow-ups" at 12.1-17.9x.
# Session 28: the second task set (seed 1) folded 41 of 50 against 40 at 12x, the first
# set's first 17 folded 15 against 17 (README "The failures"): not adopted.
faults:
  max_stretch: 14.0
