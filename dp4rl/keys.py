"""TensorDict key names used across dp4rl.

Every module reads its defaults from here, so renaming a key is a one-line change and a typo is an
``AttributeError`` instead of a silent ``KeyError`` deep in a rollout.
"""

# Camera observation (one view, OpenCV convention, see ``dp4rl.envs``).
RGB = "rgb"  # uint8 [..., H, W, 3]
DEPTH = "depth"  # float32 metres [..., H, W, 1]
INTRINSICS = "intrinsics"  # float32 [..., 3, 3]
CAM_TO_WORLD = "cam_to_world"  # float32 [..., 4, 4]
AGENT_POS = "agent_pos"  # float32 [..., S]
SUCCESS = "success"  # bool [..., 1]

# Point-cloud pipeline (``dp4rl.transforms``).
POINTS = "points"  # float32 world xyz [..., H*W, 3]
COLORS = "colors"  # float32 rgb in [0, 1] [..., H*W, 3]
POINT_MASK = "point_mask"  # bool [..., H*W]
# bool [..., H*W]: point_mask cropped to the workspace, when the crop must leave point_mask whole (a
# full-view voxel grid and world model beside a workspace point cloud).
WORKSPACE_MASK = "workspace_mask"
POINT_CLOUD = "point_cloud"  # float32 [..., N, 3] (or [..., N, 6] with rgb)
VOXEL_GRID = "voxel_grid"  # float32 [..., 10, V, V, V]

# Encoder outputs (``dp4rl.modules.encoders``).
LOCAL_FEAT = "local_feat"
STATE_FEAT = "state_feat"
GLOBAL_FEAT = "global_feat"
FEATURE_VOLUME = "feature_volume"
IMAGE_FEAT = "image_feat"
CONDITION = "condition"

# Actions and bookkeeping.
ACTION = "action"  # one step [..., A]
ACTION_CHUNK = "action_chunk"  # [..., H, A]
NEXT = "next"
EPISODE = "episode"
# bool [T]: the observation after an episode's last action, stored so that the world model's frame
# t + 1 is real at the episode's end; it has no action of its own and never starts a window.
FINAL_FRAME = "final_frame"
# int64 [..., 1]: the seed an episode's env was reset with (``dp4rl.envs.SeedEpisodes``), in every step.
EPISODE_SEED = "episode_seed"
# int64: a gathered frame's row in its storage (``FrameStorage`` adds it to every sample).
FRAME_INDEX = "frame_index"
# bool [B]: the batch's ("next", ...) frame is a stored frame, not the last one repeated as padding.
NEXT_FRAME_VALID = "next_frame_valid"
# bool [..., 1]: torchrl's InitTracker key, True at the first step of an episode.
IS_INIT = "is_init"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"

# Losses.
LOSS_ACTION = "loss_action"
LOSS_3D = "loss_3d"
LOSS_4D = "loss_4d"
