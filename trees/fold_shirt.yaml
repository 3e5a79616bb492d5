# yaml-language-server: $schema=funnels.schema.json
name: fold_shirt
description: >
  Take a crumpled shirt, funnel it to its canonical shape at the table centre, find its
  keypoints (funnelling again if they are not found), fold the sleeves in and the shirt in
  half, and measure the fold.
blackboard:
  target: {x: 0.0, y: 0.0, theta: 0.0}
report: [fold.success, fold.r_unf, funnel.iou, funnel.coverage, funnel.steps]
root:
  sequence:
    name: fold_shirt
    children:
      - reset_garment: {}
      - subtree:
          file: subtrees/funnel_keypoints.yaml
          args: {target: "{target}", metrics: "{funnel}", keypoints: "{keypoints}"}
      - fold_sleeves: {keypoints: "{keypoints}"}
      - fold_half: {keypoints: "{keypoints}"}
      - measure_fold: {target: "{target}", garment: shirt, result: "{fold}"}
      - condition: {name: fold_succeeded, expr: "fold.success"}
