# yaml-language-server: $schema=funnels.schema.json
name: iron_shirt
description: >
  Iron both sides of a shirt: funnel it so its left half lies on the ironing board,
  stroke along the board and back, slide it over so its right half lies there, stroke
  again (Cloth Funnels' ironing heuristic: no keypoints, one open-loop stroke per side).
  SUCCESS when each half lay at least a quarter flat on the board in a stroke (sim).
blackboard:
  # The sim's board runs along y at the table's centre, 30 cm wide: upright and 15 cm to
  # the right, the shirt's left half (its own -x) lies on it; 15 cm to the left, its right.
  left_on_board: {x: 0.15, y: 0.0, theta: 0.0}
report: [ironed.left, ironed.right, funnel_left.iou]
backend:
  sim: {scene: ironing}
root:
  sequence:
    name: iron_shirt
    children:
      - reset_garment: {}
      - subtree:
          name: funnel_left
          file: subtrees/funnel.yaml
          args: {target: "{left_on_board}", until: {iou: 0.75}, metrics: "{funnel_left}"}
      - iron_side: {side: left, result: "{ironed}"}
      # The same shirt slid 30 cm to the left, not funnelled again: a second funnel may
      # turn it over (its reward takes a turned-over shirt as canonical) and lay the same
      # half on the board again; the slide keeps which side is up.
      - slide_garment: {offset: [-0.30, 0.0]}
      - iron_side: {side: right, result: "{ironed}"}
      # Sim only (elsewhere nothing measures it): a half ironed lies 37-54 % flat on the
      # board in a stroke (10 hard shirts, README), one never on it under 3 %.
      - condition: {name: both_halves_ironed, expr: "ironed.left == null or (ironed.left >= 0.25 and ironed.right >= 0.25)"}
