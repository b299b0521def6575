# Toy sizes for smoke tests and pipeline checks: a run takes seconds and learns nothing.
name: tiny
num_demos: 2
image_size: 32
num_points: 64
batch_size: 4
num_updates: 4
eval_every: 2
eval_episodes: 1
eval_workers: 1  # evaluation env processes (eval.workers)
demo_workers: 1  # processes collecting missing demos (data.workers)
voxel_bounds: workspace
precompute_transforms: true
lr_warmup_steps: 2
encoder:
  voxel_resolution: 8
  voxel_norm: group
  voxel_pose: true        # agent_pos into the voxel UNet's coarsest stage, as the paper feeds the robot pose
  global_feature_dim: 0   # no pooled volume summary in the condition: the point encoder samples the volume
  volume_channels: 16
  volume_dropout: 0.0     # training: a frame's sampled volume zeroed with this probability (docs/config.md)
  voxel_bf16: false       # bfloat16 autocast for the 3D UNet (opt-in, docs/config.md)
  voxel_frames: last      # the 3D UNet encodes the current frame only; both frames' points sample it (docs/config.md)
  image_crop_size: 28     # encoder=dp: a random 32 -> 28 crop (the centre at evaluation)
unet:
  down_dims: [16, 32]
  step_embed_dim: 16
num_inference_steps: 10
world_model:
  num_gaussians: 64
  render_size: 16
  hidden_dim: 16
  depth_scale: 0.3
  coverage_weight: 1.0
  warmup_steps: 2
  workspace_only: true
  max_frames: 4
