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
