# yaml-language-server: $schema=../funnels.schema.json
name: funnel_keypoints
description: >
  Funnel the garment, then find its keypoints; if either fails (the funnel does not
  converge, or a sleeve tucked under the body passes the funnel's IoU test but not the
  keypoint checks), funnel again starting from a fresh fling, up to three attempts by default.
args:
  target: {default: {x: 0.0, y: 0.0, theta: 0.0}, description: "goal pose on the table (m, rad)"}
  until: {default: {iou: 0.75}, description: "convergence thresholds (iou, coverage, r_ca)"}
  max_steps: {default: 10, description: "actions per attempt"}
  attempts: {default: 3, description: "funnels tried in all, each after the first from a fresh fling"}
  metrics: {required: true, description: "the caller's key the funnel's metrics are written to"}
  keypoints: {required: true, description: "the caller's key the keypoints are written to"}
root:
  retry:
    name: funnel_until_keypoints
    attempts: "{attempts}"
    child:
      sequence:
        name: funnel_then_keypoints
        children:
          - canonicalize_align:
              name: canonicalize
              target: "{target}"
              until: "{until}"
              max_steps: "{max_steps}"
              policy: expert
              metrics: "{metrics}"
          - detect_keypoints: {detector: template, keypoints: "{keypoints}"}
