# `make demo`: the main job end to end on the embedded default (procedural scenes, builtin
# simulator, tiny model, CPU). Every key is a field of training.demo.DemoConfig.
#   python -m training.demo --config configs/demo.yaml out=outputs/demo [key=value ...]
out: outputs/demo
datagen_config: configs/datagen/procedural.yaml
datagen_overrides: []
workers: 2
model_size: tiny
num_views: 8
resolution: [224, 168]
seed: 0
# stage 5: a short training run (configs/train/tiny.yaml at a smaller size), then stage 6: SLAM
# evaluation of held-out sequences with the initial and the trained weights
train_config: configs/train/tiny.yaml
train_steps: 100
train_resolution: [112, 84]
train_views: 6
train_overrides: []
eval_sequences: 1
eval_frames: 80
