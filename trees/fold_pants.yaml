# yaml-language-server: $schema=funnels.schema.json
name: fold_pants
description: Funnel a crumpled pair of pants, find its keypoints, fold it in half lengthwise.
blackboard:
  target: {x: 0.0, y: 0.0, theta: 0.0}
report: [fold.success, fold.r_unf, fold.halves_gap, funnel.iou, funnel.steps]
backend:
  sim: {category: pants}
root:
  sequence:
    name: fold_pants
    children:
      - reset_garment: {}
      - subtree:
          file: subtrees/funnel_keypoints.yaml
          # Pants funnel lower than shirts (hard pants' best-step IoU 0.691 against shirts'
          # 0.796 in the funnel table): the shirts' 0.75 sits 0.05 under theirs, so 0.65 here.
          args: {target: "{target}", until: {iou: 0.65}, metrics: "{funnel}", keypoints: "{keypoints}"}
      - fold_pants: {keypoints: "{keypoints}"}
      - measure_fold: {target: "{target}", garment: pants, result: "{fold}"}
      - condition: {name: fold_succeeded, expr: "fold.success"}
