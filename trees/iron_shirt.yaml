# yaml-language-server: $schema=funnels.schema.json
name: iron_shirt
description: >
  Iron both sides of a shirt: funnel it so its left half lies on the ironing board,
  stroke along the board and back, then the same for the right half (Cloth Funnels'
  ironing heuristic: no keypoints, one open-loop stroke per side).
blackboard:
  # The sim's board runs along y at the table's centre, 30 cm wide: upright and 15 cm to
  # the right, the shirt's left half (its own -x) lies on it; 15 cm to the left, its right.
  left_on_board: {x: 0.15, y: 0.0, theta: 0.0}
  right_on_board: {x: -0.15, y: 0.0, theta: 0.0}
report: [ironed.left, ironed.right, funnel_left.iou, funnel_right.iou]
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
      - subtree:
          name: funnel_right
          file: subtrees/funnel.yaml
          args: {target: "{right_on_board}", until: {iou: 0.75}, metrics: "{funnel_right}"}
      - iron_side: {side: right, result: "{ironed}"}
