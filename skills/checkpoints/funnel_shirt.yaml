# Training config of skills/checkpoints/funnel_shirt.pt, a CPU-sized shirt funnel policy.
# Trained with:  funnels train funnel --config skills/checkpoints/funnel_shirt.yaml --out runs/funnel_shirt
# (stopped after 14 episodes: add --max-episodes 14; see README "The learned policy"). Where it departs from the paper's values
# (configs/train_funnel.yaml), the comment says why: this run has ~40 CPU minutes, the
# paper 12,500 episodes on 4 GPUs for 2 days.
category: shirt
policy: {variant: compact}      # 0.8 M parameters, 96 views of 64 px (the paper-size net is a GPU net)
episodes: 60
steps_per_episode: 4            # paper 8: the first flings carry most of the reward on hard tasks
kind: hard                      # the evaluation is on hard shirts
lr: 0.001                       # the public implementation's (paper 1e-4): only a few hundred updates
loss: smooth_l1                 # the public implementation's; robust to the rare large negative delta
batch_size: 16
updates_per_step: 6             # data is what is expensive here, updates are cheap
exploration:                    # paper: start 1, half-lives 5000 / 2500 actions; here ~200 actions in all
  start: 0.5
  half_life_primitive: 150
  half_life_params: 75
  minimum: 0.1
warm_start: {episodes: 15}      # expert demonstrations first (mapped to the nearest policy pixel)
replay: {min_size: 16}
workers: 1                      # one simulation at a time on this 2-core machine
checkpoint_every: 2
max_refusals: 6                 # random flings near +-90 deg are often out of reach: try others
threads: 1
seed: 0
