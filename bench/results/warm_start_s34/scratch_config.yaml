# Session 34: skills/checkpoints/funnel_shirt.yaml with no warm start (RL from scratch), stopped by
# --time-limit 1500 after 37 episodes; see README "The learned policy".
category: shirt
policy: {variant: compact}      # 0.8 M parameters, 96 views of 64 px (the paper-size net is a GPU net)
episodes: 75
steps_per_episode: 5            # paper 8: the first flings carry most of the reward on hard tasks
kind: hard                      # the evaluation is on hard shirts
lr: 0.001                       # the public implementation's (paper 1e-4): only about 1,300 updates
loss: smooth_l1                 # the public implementation's; robust to the rare large negative delta
batch_size: 16
updates_per_step: 6             # data is what is expensive here, updates are cheap
exploration:                    # paper: start 1, half-lives 5000 / 2500 actions
  start: 0.5
  half_life_primitive: 150
  half_life_params: 75
  minimum: 0.1
warm_start:                     # none: epsilon-greedy from the first episode
  episodes: 0
  margin_weight: 0.0
replay: {min_size: 16}
workers: 2                      # parallel sim workers on Ray (2 cores here)
checkpoint_every: 2
max_refusals: 6                 # random flings near +-90 deg are often out of reach: try others
threads: 1
seed: 0
