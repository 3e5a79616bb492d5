# yaml-language-server: $schema=funnels.schema.json
name: two_poses
description: Funnel a skirt to the table centre, then 5 cm on and turned 30 degrees, each with its retries.
report: [centred.iou, turned.iou, turned.steps]
backend:
  sim: {category: skirt}
root:
  sequence:
    - reset_garment: {}
    - subtree:
        name: centre
        file: subtrees/funnel.yaml
        args: {target: {x: 0.0, y: 0.0, theta: 0.0}, until: {iou: 0.75}, metrics: "{centred}"}
    - subtree:
        name: turn
        file: subtrees/funnel.yaml
        args: {target: {x: 0.0, y: 0.05, theta: 0.5236}, until: {iou: 0.75}, metrics: "{turned}"}
