# funnels training config (written by funnels train funnel)
category: shirt
policy: {variant: compact, fling_place: target, fling_place_offset: 0.1}
episodes: 60
steps_per_episode: 5
kind: hard
hard_fraction: 0.75
split: train
tasks: null
sim: {}
lr: 0.001
weight_decay: 0.0
loss: smooth_l1
batch_size: 16
updates_per_step: 6.0
grad_clip: null
delta_reward_scale: 0.072
alpha_rewards: 0.6
tau: 0.3
exploration: {start: 0.5, half_life_primitive: 150.0, half_life_params: 75.0, minimum: 0.1}
warm_start: {episodes: 60, execute: mapped, max_map_error_px: 6.0, margin_weight: 1.0, margin: 0.8, margin_radius_px: 2}
replay: {capacity: 100000, shard_size: 64, dtype: float16, min_size: 16, cache_shards: 64}
eval: {every: 0, tasks: null, n: 4, steps: 10}
workers: 2
checkpoint_every: 2
max_refusals: 6
refusal_target: null
reachability: true
device: auto
threads: 1
seed: 1
