# SLAM runner defaults (the published settings; see slamformer/slam/config.py for every key).
image_width: 518        # 518 for SLAM-Former v1 / V1.1, 224 for V1.1-long
stride: 1
max_frames: 0           # 0 = all
device: auto            # auto | cpu | cuda | cuda:N
dtype: float32          # bfloat16 on a GPU for speed
model_size: ""          # only for plain state dicts that do not say their size (large | small | tiny)
head_chunk: 16
keyframe:
  mode: detect          # detect (2-frame test) | all (every frame is a keyframe)
  tau: 0.1              # camera-centre distance, network output scale
  rotation_deg: 0.0     # 0 = off (as published)
backend:
  enabled: true         # false = frontend only
  every: 10             # T
pruning:
  schedule: none        # none | constant | sqrt | log
  gamma: 0.5            # constant ratio
  pool_frames: 10       # sqrt / log: no pruning up to this many keyframes
output:
  per_frame_poses: false
  conf_percentile: 15.0
  voxel_size_m: 0.0
  dense_npz: false
  frontend_outputs: false
viewer:                 # the run in rerun (pip install -e ".[viz]"); on the command line viewer=rerun
  kind: none            # none | rerun
  save: ""              # .rrd written as the run goes (rerun PATH opens it)
  live: auto            # auto (none with save, else spawn) | spawn | connect | serve | off
