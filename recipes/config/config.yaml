# DP4 on robosuite: `python recipes/dp4_robosuite.py [task=stack] [encoder=dp3] [preset=paper] [key=value ...]`.
# Groups: task (lift, stack, door, can), encoder (dp4, dp3, dp3_rgb, dp), preset (cpu, paper).
defaults:
  - task: lift
  - encoder: dp4
  - preset: cpu
  - override hydra/job_logging: stdout   # the console; the recipe adds the log file of the run's folder
  - _self_

mode: train               # train | eval (eval needs checkpoint=...; writes <run folder>/eval/<checkpoint name>/)
checkpoint: null          # mode=eval: the checkpoint file to evaluate
resume: false             # continue from <run_dir>/checkpoints/last.pt
seed: 0                   # seeds torch, numpy, python and the training data order
device: auto              # auto: cuda when available, else cpu
run_dir: runs/${task.name}-${encoder.name}-${preset.name}-seed${seed}

data:
  root: data/${task.name}-${preset.image_size}px   # demos are collected here when missing
  num_demos: ${preset.num_demos}
  seed: 0                 # demo attempt k uses seed + k; evaluation seeds start at eval.seed
  workers: ${preset.demo_workers}   # processes collecting missing demos (the same dataset for any number)

# Diffusion Policy's horizon terms (paper: 4, 2, 3).
horizon: 4
n_obs_steps: 2
n_action_steps: 3

optim:
  lr: 1.0e-4
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
  warmup_steps: ${preset.lr_warmup_steps}  # linear warm-up, then cosine decay to 0 at the last update
  grad_clip: 1.0

ema:
  power: 0.75
  max_decay: 0.9999

checkpoints:              # checkpoints/last.pt is always written at each evaluation (resume=true reads it)
  best: true              # also checkpoints/best.pt: the EMA policy of the best evaluation so far (the latest of ties)
  every_eval: false       # also checkpoints/step<N>.pt at every evaluation (~100 MB each at the cpu preset)

eval:
  every: ${preset.eval_every}       # updates between evaluations (and checkpoints)
  episodes: ${preset.eval_episodes}
  seed: 100000                       # held out: demos use seeds data.seed .. data.seed + attempts
  max_steps: ${task.max_steps}
  videos: 2                          # episodes recorded per evaluation (mp4 with imageio-ffmpeg, else GIF)
  workers: ${preset.eval_workers}    # evaluation processes (TorchRL MultiAsyncCollector); 1 = this process

logger:
  backend: csv            # csv | tensorboard | wandb
  project: dp4rl
  log_every: 50

hydra:
  run:
    dir: .                # Hydra writes nothing of its own (no output subdir, console logging only)
  output_subdir: null
  job:
    chdir: false
  job_logging:
    formatters:
      simple:
        format: "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
