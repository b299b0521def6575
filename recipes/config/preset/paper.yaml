# The paper's sizes (an H100 trains this; expect days on a CPU).
name: paper
num_demos: 100
image_size: 84
num_points: 512
batch_size: 128
num_updates: 100000
eval_every: 5000
eval_episodes: 50
eval_workers: 1  # evaluation env processes (eval.workers)
demo_workers: 1  # processes collecting missing demos (data.workers)
voxel_bounds: scene   # the paper's global grid: the whole view, from the uncropped cloud
precompute_transforms: false  # a 100^3 voxel grid is 40 MB a frame: computed per sample instead of held for every frame
lr_warmup_steps: 500
encoder:
  voxel_resolution: 96    # the paper voxelizes at 100; the 3D UNet needs a multiple of 8
  voxel_norm: group
  voxel_pose: true        # agent_pos into the voxel UNet's coarsest stage, as the paper feeds the robot pose
  global_feature_dim: 0   # no pooled volume summary in the condition: the point encoder samples the volume
  volume_channels: 64
  volume_dropout: 0.0     # training: a frame's sampled volume zeroed with this probability (docs/config.md)
  voxel_bf16: false       # bfloat16 autocast for the 3D UNet (opt-in, docs/config.md)
  voxel_frames: all       # the 3D UNet encodes every observed frame
  image_crop_size: 76     # encoder=dp: Diffusion Policy's random 84 -> 76 crop (the centre at evaluation)
unet:
  down_dims: [512, 1024, 2048]
  step_embed_dim: 128
num_inference_steps: 10
world_model:
  num_gaussians: 4096
  render_size: 128
  hidden_dim: 256
  depth_scale: 1.0        # metres: the whole view's depth extent (walls 2-3 m away)
  coverage_weight: 1.0
  warmup_steps: 500
  workspace_only: false   # render and score the whole view, as the paper
  max_frames: null
