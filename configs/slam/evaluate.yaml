# python -m training.evaluate defaults (see training/evaluate.py: EvalConfig).
keyframes: detect        # detect (runner's test, the paper) | dataset (is_keyframe frames) | all
frontend_only: true      # second run without backend: frontend-only ATE
reconstruction: true
num_points: 200000       # NICER-SLAM: 200k sampled points per side
gt_points_per_keyframe: 20000
icp: true
icp_threshold_m: 0.1
completion_threshold_m: 0.05
seed: 0
slam:                    # the runner's config (configs/slam/default.yaml keys)
  image_width: 518
  keyframe:
    tau: 0.1
  backend:
    every: 10
  pruning:
    schedule: none
  output:
    conf_percentile: 15.0
