# A second warm-start stage on top of skills/checkpoints/funnel_shirt.pt: 60 more warm-start
# episodes on other shirts (seed 1), from stage 1's weights. The example of fine-tuning a
# checkpoint; run as
#   funnels train funnel --config skills/checkpoints/funnel_shirt_stage2.yaml \
#       --init-from skills/checkpoints/funnel_shirt.pt --out runs/funnel_shirt_stage2 --time-limit 2400
# Session 40 (49 episodes in the 40 min): final IoU 0.440 on the funnel table's hard shirts
# against stage 1's 0.488, so not shipped (README "The learned policy").
base: funnel_shirt.yaml         # everything else as stage 1
episodes: 60
warm_start: {episodes: 60}      # every episode a demonstration, as in stage 1
seed: 1                         # other shirts than stage 1's (seed 0)
