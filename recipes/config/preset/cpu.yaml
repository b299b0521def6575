# Small sizes that train in minutes on a 2-core CPU (the default). Measured choices, see docs/config.md.
name: cpu
num_demos: 40
image_size: 84
num_points: 256
batch_size: 16
num_updates: 3000
eval_every: 1500
eval_episodes: 20
eval_workers: 2  # evaluation env processes: 2 use both cores while training waits (28 s less per 20-episode evaluation, same episodes)
demo_workers: 2  # processes collecting missing demos (data.workers): both cores, the same dataset
voxel_bounds: workspace   # the crop box at V=16 (a 2.7 m view at 16 voxels would be 17 cm each)
precompute_transforms: true  # points and voxel grids once per stored frame (~0.25 MB each), not per sample: -55 ms an update
lr_warmup_steps: 100
encoder:                  # keyword arguments of the registry's encoders (dp4rl.modules.encoders)
  voxel_resolution: 16    # the 3D UNet is ~8x slower per halving of the voxel size
  voxel_norm: group
  voxel_pose: true        # agent_pos into the voxel UNet's coarsest stage, as the paper feeds the robot pose
  global_feature_dim: 0   # no pooled volume summary in the condition: the point encoder samples the volume
  volume_channels: 16
  volume_dropout: 0.0     # training: a frame's sampled volume zeroed with this probability (docs/config.md)
  voxel_bf16: false       # bfloat16 autocast for the 3D UNet (opt-in, docs/config.md)
  voxel_frames: last      # the 3D UNet encodes the current frame only; both frames' points sample it (docs/config.md)
  image_crop_size: 76     # encoder=dp: Diffusion Policy's random 84 -> 76 crop (the centre at evaluation)
unet:
  down_dims: [64, 128, 256]
  step_embed_dim: 128
num_inference_steps: 10
world_model:
  num_gaussians: 512
  render_size: 64
  hidden_dim: 128
  depth_scale: 0.3        # metres: depth errors in units of the workspace's depth extent (docs/world_model.md)
  coverage_weight: 1.0    # rendered alpha vs what the depth term scores, on every pixel
  warmup_steps: 500       # the deformation net is frozen (not skipped) for this many updates
  workspace_only: true    # compare renders only where the cropped cloud can explain the pixels
  max_frames: 2           # frames of each batch rendered (the world model is ~30% of a CPU update at 4)
