# A second warm-start stage on top of skills/checkpoints/funnel_shirt.pt: 60 more warm-start
# episodes on other shirts (seed 1), from stage 1's weights (skills/checkpoints/funnel_shirt.yaml).
# The example of fine-tuning a checkpoint; run as
#   funnels train funnel --config skills/checkpoints/funnel_shirt_stage2.yaml \
#       --init-from skills/checkpoints/funnel_shirt.pt --out runs/funnel_shirt_stage2 --time-limit 2400
# Session 40 (49 episodes in the 40 min): final IoU 0.440 on the funnel table's hard shirts
# against stage 1's 0.488, so not shipped (README "The learned policy"). Everything else as stage 1.
category: shirt
policy:
  variant: compact              # 0.8 M parameters, 96 views of 64 px (the paper-size net is a GPU net)
  fling_place: target           # the paper's Aligned-Fling: laid at the target, not where grasped
  fling_place_offset: 0.1       # released 0.1 m behind the target (bench/mapped_expert.py, train shirts)
episodes: 60
steps_per_episode: 5            # paper 8: the first flings carry most of the reward on hard tasks
kind: hard                      # the evaluation is on hard shirts
lr: 0.001                       # the public implementation's (paper 1e-4): only about 1,300 updates
loss: smooth_l1                 # the public implementation's; robust to the rare large negative delta
batch_size: 16
updates_per_step: 6             # data is what is expensive here, updates are cheap
exploration:                    # paper: start 1, half-lives 5000 / 2500 actions (unused here: every
  start: 0.5                    # episode is a demonstration)
  half_life_primitive: 150
  half_life_params: 75
  minimum: 0.1
warm_start:                     # every episode acted by the sim expert, mapped to the nearest policy pixel:
  episodes: 60                  # a few hundred actions teach more as demonstrations than as exploration
  margin_weight: 1.0            # DQfD's large-margin loss: the expert's pixel must beat the rest of its view
replay: {min_size: 16}
workers: 2                      # parallel sim workers on Ray (2 cores here)
checkpoint_every: 2
max_refusals: 6                 # random flings near +-90 deg are often out of reach: try others
threads: 1
seed: 1                         # other shirts than stage 1's (seed 0)
