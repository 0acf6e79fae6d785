# The embedded default: a small multi-room, multi-floor procedural dataset that finishes in a
# few minutes on a 2-core CPU. Every key is a field of datagen.config.DatagenConfig.
#   python -m datagen generate --config configs/datagen/procedural.yaml out=/tmp/procedural
seed: 0
split: train
trajectories_per_scene: 2
scenes:
  source: procedural
  count: 4
  presets: [apartment, loft, multi-floor, house]
  seed: 0
sim:
  backend: builtin
  agent_height: 1.5
  agent_radius: 0.18
  cell_size: 0.05
start_goal:
  min_geodesic_m: 10.0        # the paper's constraint
  max_geodesic_m: 14.0        # keeps the default small: ~100-170 keyframes per sequence
  require_different_regions: true
  require_floor_change: false
  floor_change_fraction: 0.5  # every second trajectory of a multi-floor scene takes the stairs
  candidates: 400
  max_tries: 200
trajectory:
  step_m: 0.02
  camera_height_m: 1.4
  height_jitter_m: 0.05
  lookahead_m: 1.0
  max_yaw_deg_per_m: 90.0
  pitch_deg: -5.0
  look_around_every_m: 6.0
  look_around_yaw_deg: 60.0
  keyframe_translation_m: 0.1  # tau
  keyframe_rotation_deg: 10.0
perturb:
  enabled: true
  distribution: gaussian
  rotation_deg: [3.0, 2.0, 1.0]      # yaw, pitch, roll std
  translation_m: [0.03, 0.02, 0.03]  # world x, y (up), z std
  min_clearance_m: 0.1
  min_valid_depth_fraction: 0.9
  max_tries: 20
render:
  width: 160
  height: 120
  hfov_deg: 90.0
  rgb_format: jpg
  depth_format: png
