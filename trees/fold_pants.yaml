# yaml-language-server: $schema=funnels.schema.json
name: fold_pants
description: Funnel a crumpled pair of pants, find its keypoints, fold it in half lengthwise.
blackboard:
  target: {x: 0.0, y: 0.0, theta: 0.0}
report: [fold.success, fold.r_unf, funnel.iou, funnel.steps]
backend:
  sim: {category: pants}
root:
  sequence:
    name: fold_pants
    children:
      - reset_garment: {}
      - subtree:
          file: subtrees/funnel_keypoints.yaml
          args: {target: "{target}", metrics: "{funnel}", keypoints: "{keypoints}"}
      - fold_pants: {keypoints: "{keypoints}"}
      - measure_fold: {target: "{target}", garment: pants, result: "{fold}"}
      - condition: {name: fold_succeeded, expr: "fold.success"}
