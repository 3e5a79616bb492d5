# yaml-language-server: $schema=../funnels.schema.json
name: funnel
description: >
  Canonicalize-align the garment at a target pose until converged; if that fails, try
  again (once by default), starting from a fresh fling.
args:
  target: {default: {x: 0.0, y: 0.0, theta: 0.0}, description: "goal pose on the table (m, rad)"}
  until: {default: {iou: 0.75}, description: "convergence thresholds (iou, coverage, r_ca)"}
  max_steps: {default: 10, description: "actions per attempt"}
  attempts: {default: 2, description: "funnels tried in all, each after the first from a fresh fling"}
  metrics: {required: true, description: "the caller's key the funnel's metrics are written to"}
root:
  retry:
    name: retry_from_fling
    attempts: "{attempts}"
    child:
      canonicalize_align:
        name: canonicalize
        target: "{target}"
        until: "{until}"
        max_steps: "{max_steps}"
        policy: expert
        metrics: "{metrics}"
