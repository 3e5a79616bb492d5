# funnels train funnel: the paper's hyper-parameters (Cloth Funnels; shared/REFERENCE.md).
# Every value here is TrainConfig's default; copy this file and change what you need.
# The public implementation's values are in the comments.
category: shirt
policy: {variant: paper}        # U-Net 32-64-128-256-256 / 128-64-32-32, 16 rotations x 6 scales, 128 px
episodes: 12500
steps_per_episode: 8            # 10 at evaluation
kind: mixed                     # hard and easy tasks
hard_fraction: 0.75
split: train
lr: 0.0001                      # implementation: 0.001
loss: mse                       # implementation: smooth_l1
batch_size: 32                  # not given in the paper
updates_per_step: 1.0
delta_reward_scale: 0.072       # the implementation's divisor of the delta rewards
alpha_rewards: 0.6              # implementation: 0.35
tau: 0.3
exploration:
  start: 1.0
  half_life_primitive: 5000     # implementation: 10000
  half_life_params: 2500        # implementation: 5000
  minimum: 0.0
warm_start: {episodes: 0, execute: mapped, margin_weight: 0.0}  # margin: DQfD's loss on demonstrations (not the paper's)
replay: {capacity: 100000, shard_size: 64, dtype: float16, min_size: 8}
workers: 2                      # parallel sim workers on Ray; 0: in this process
checkpoint_every: 10
max_refusals: 3                 # refused actions in a row that end an episode
refusal_target: null            # e.g. -1: store refused actions with this target (not the paper's)
device: auto                    # the GPU when there is one
seed: 0
