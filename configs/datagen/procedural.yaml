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
  params: {}                  # generator overrides (datagen.scenes.procedural.generate), e.g.
                              # {lighting: false} for unlit scenes (default: lighting baked into COLOR_0)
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
  min_regions: 4               # chain further goals on until the route crossed 4 rooms (datagen.route)
  max_extra_goals: 3
  leg_min_geodesic_m: 3.0
  leg_max_geodesic_m: 15.0
trajectory:
  step_m: 0.02
  camera_height_m: 1.4
  height_jitter_m: 0.05
  lookahead_m: 1.0
  max_yaw_deg_per_m: 60.0     # heading rate limit: at most 6 degrees per tau while walking
  heading_smoothing_m: 1.0
  pitch_deg: -5.0
  look_around_every_m: 6.0
  look_around_yaw_deg: 60.0
  keyframe_translation_m: 0.1  # tau
  keyframe_rotation_deg: 10.0
  look_around_min_free_m: 1.0  # sweeps turn towards open space, only as far as 1 m stays free
  avoid_wall_view_m: 0.8       # turn the view up to 30 deg away from a wall nearer than this
  path_shaping: true           # datagen.path_shaping: walk like a person, not along the walls
  path_clearance_m: 0.5        # keep this far from walls/furniture where the space allows
  end_free_view_m: 1.0         # the last view has this much free space ahead (end cut back ...)
  end_max_trim_m: 2.0          # ... by at most this much)
perturb:
  enabled: true
  mode: smooth                 # smooth: camera motion along the path; independent: a draw per keyframe (old)
  distribution: gaussian       # (mode independent only)
  rotation_deg: [2.5, 2.0, 1.0]      # yaw, pitch, roll std
  translation_m: [0.03, 0.02, 0.03]  # world x, y (up), z std
  correlation_length_m: 0.75   # 1/e autocorrelation length of the slow part, metres of path
  jitter_fraction: 0.15        # relative std of the fast part (hand/head jitter) ...
  jitter_length_m: 0.1         # ... and its correlation length
  min_clearance_m: 0.1
  min_valid_depth_fraction: 0.9
  min_median_depth_m: 0.5      # reject views of something nearer than this (median valid depth)
  near_depth_m: 0.5
  max_near_share: 0.5          # ... or with more than half of the pixels nearer than near_depth_m
  min_grey_std: 10.0           # ... or blank (grey-level std, 0-255)
  max_tries: 20
render:
  width: 160
  height: 120
  hfov_deg: 90.0
  rgb_format: jpg
  depth_format: png
