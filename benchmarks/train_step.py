"""DP4 against DP3 at the recipe's sizes: the training update and its parts, chunk latency, the control step.

Builds both from the recipe's own config and ``make_*`` functions on a real Lift demo dataset (two
episodes collected into a temporary folder unless ``--data`` names one), each once, then times in
this one process, one thread, every table's variants interleaved (A, B, A, B, ...): median process
CPU time and median wall time over ``--repeats`` rounds, with the load average.

- The training update as the recipe runs it (sample a batch with its sample-time transforms,
  ``DP4Loss`` forward, backward, gradient clipping, AdamW) for ``encoder=dp3`` and ``encoder=dp4``, DP4
  both during the deformation warm-up (the deformation net frozen) and after it, and after it with the
  torch rasterizer instead of the compiled one (what the CPU default was), with the opt-in bfloat16
  voxel UNet, and as the cpu preset had it before its speed choices (``BEFORE``: every observed
  frame's volume, 4 rendered frames). Targets: DP4 / DP3 <= 2.0 (stretch 1.6).
- The parts of those updates, timed separately in the same rounds: the encoded batch is cut from
  the encoders (detached leaves), so the actor's and the world model's forward+backward run alone
  and the encoders' backward takes the gradients they leave on the cut. Same operations as the
  update, plus two backward calls; their sum is printed next to the whole update.
- The chunk latency at batch 1 with DDIM 10 (encoder + actor, in inference mode as the recipe's
  evaluation runs them; the world model is not part of the policy). Targets: DP3 <= 25 ms, DP4 <= DP3
  + 3 ms. Also DP3's chunk with each UNet convolution its own call, as sampling ran before its
  convolutions became one matrix product each (``_SamplingMatrix``).
- The control step from a raw RGB-D observation of the eval env (``make_eval_env``): its observation
  transforms (depth -> points, crop, FPS, voxels, frame history), then encoder + DDIM chunk at batch
  1, as at a re-planning step; with the robosuite step itself (physics and rendering) for scale.

Run: ``OMP_NUM_THREADS=1 python benchmarks/train_step.py [--preset cpu] [key=value ...]``; extra
``key=value`` arguments are Hydra overrides of the recipe config.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from common import Stopwatch, Timing, load_average, print_table, time_interleaved  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from omegaconf import DictConfig  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from dp4_recipe_utils import (  # noqa: E402
    make_buffer,
    make_dataset,
    make_eval_env,
    make_loss,
    make_optimizer,
    make_policy,
    task_bounds,
)

from dp4rl import keys  # noqa: E402
from dp4rl.modules.diffusion import unet  # noqa: E402
from dp4rl.modules.encoders import GlobalVoxelEncoder  # noqa: E402


@dataclass
class Method:
    """One method's recipe objects, built once."""

    name: str
    cfg: DictConfig
    policy: object
    loss: torch.nn.Module
    buffer: object
    optimizer: torch.optim.Optimizer

    @property
    def world(self):
        return self.loss.world_model_loss if self.loss.uses_world_model else None


#: The cpu preset's DP4 before its speed choices (validated in docs/world_model_validation.md): the row
#: that shows what they save.
BEFORE = ("preset.encoder.voxel_frames=all", "preset.world_model.max_frames=4")
BEFORE_LABEL = "every frame's volume, 4 rendered frames"
#: The DP3 chunk as sampling ran it before its convolutions became matrix products (``_SamplingMatrix``).
BEFORE_MATRICES = "dp3, action chunk, B=1, DDIM 10, each convolution its own call"


def build(encoder: str, overrides: list[str]) -> Method:
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        cfg = compose(config_name="config", overrides=[f"encoder={encoder}", *overrides])
    device = torch.device("cpu")
    dataset = make_dataset(cfg)
    bounds = task_bounds(cfg)
    policy = make_policy(cfg, dataset, device)
    loss = make_loss(cfg, policy, dataset.frames[keys.ACTION].shape[-1], bounds, device)
    buffer = make_buffer(cfg, dataset, loss, bounds, torch.Generator().manual_seed(0))
    optimizer, _ = make_optimizer(cfg, loss)
    return Method(encoder, cfg, policy, loss, buffer, optimizer)


def set_phase(method: Method, warmed_up: bool, rasterizer: str, bf16: bool = False) -> None:
    """Puts DP4's world model before (deformation net frozen) or after its warm-up, rendering with ``rasterizer``,
    its voxel UNet in float32 or (``bf16``, the opt-in ``encoder.voxel_bf16``) under bfloat16 autocast."""
    if method.world is not None:
        method.world.step.fill_(method.world.warmup_steps if warmed_up else 0)
        method.world.rasterizer.backend = rasterizer
    for module in method.loss.encoder.modules():
        if isinstance(module, GlobalVoxelEncoder):
            module.voxel_bf16 = bf16


def optimizer_step(method: Method) -> None:
    if method.cfg.optim.grad_clip:
        torch.nn.utils.clip_grad_norm_(method.loss.parameters(), method.cfg.optim.grad_clip)
    method.optimizer.step()


def update_fn(method: Method, warmed_up: bool, rasterizer: str, bf16: bool = False):
    """One training update as the recipe's loop runs it."""

    def update() -> None:
        set_phase(method, warmed_up, rasterizer, bf16)
        losses = method.loss(method.buffer.sample())
        method.optimizer.zero_grad(set_to_none=True)
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        optimizer_step(method)

    return update


def update_in_parts(
    method: Method, watch: Stopwatch, warmed_up: bool, rasterizer: str, bf16: bool = False
) -> None:
    """The update of :func:`update_fn` with its parts timed; the encoded batch is cut at the encoders."""
    loss = method.loss
    set_phase(method, warmed_up, rasterizer, bf16)
    method.optimizer.zero_grad(set_to_none=True)
    with watch.part("sampling"):
        batch = method.buffer.sample()
    with watch.part("encoders forward+backward"):
        encoded = loss.encoder(batch.copy())
    outputs = {
        key: value for key in loss.encoder.out_keys
        if isinstance(value := encoded.get(key), torch.Tensor) and value.requires_grad
    }
    cut = encoded.copy()
    for key, value in outputs.items():
        cut.set(key, value.detach().requires_grad_(True))
    with watch.part("actor forward+backward"):
        loss.action_loss(cut)[keys.LOSS_ACTION].backward()
    if method.world is not None:
        with watch.part("world model forward+backward"):
            terms = method.world(cut)
            weights = ((keys.LOSS_3D, loss.lambda_3d), (keys.LOSS_4D, loss.lambda_4d))
            sum(weight * terms[key] for key, weight in weights if weight > 0).backward()
    with watch.part("encoders forward+backward"):
        reached = [key for key in outputs if cut.get(key).grad is not None]
        torch.autograd.backward([outputs[key] for key in reached], [cut.get(key).grad for key in reached])
    with watch.part("optimizer (clip + AdamW)"):
        optimizer_step(method)


def chunk_fn(method: Method, sampling_matrices: bool = True):
    """One action chunk at batch 1: encoder + DDIM actor on a sampled window's observations.

    With ``sampling_matrices=False``, on a copy of the actor whose convolutions each run as their own
    call (the UNet's sampling before ``_SamplingMatrix``): the copy decides its path at its first
    call, made here with the matrix size limit at 0, and keeps that decision.
    """
    observation = method.buffer.sample()[:1].select(*method.policy.encoder.in_keys)
    encoder, actor = method.policy.encoder, method.policy.actor
    if not sampling_matrices:
        actor, limit = copy.deepcopy(actor), unet._SAMPLING_MATRIX_MAX_ENTRIES
        unet._SAMPLING_MATRIX_MAX_ENTRIES = 0
        try:
            with torch.inference_mode():
                actor(encoder(observation.copy()))
        finally:
            unet._SAMPLING_MATRIX_MAX_ENTRIES = limit
    actor.generator = torch.Generator().manual_seed(0)

    def act() -> None:
        with torch.inference_mode():  # as the recipe's evaluation runs the policy
            actor(encoder(observation.copy()))

    return act


def control_fns(method: Method) -> dict:
    """The eval env's pieces of one control step, each a callable, on a real raw RGB-D observation."""
    env = make_eval_env(method.cfg, method.policy, torch.device("cpu"))
    env.set_seed(0)
    state = env.reset()
    state.set(keys.ACTION, env.action_spec.zero())
    base_in = env.transform.inv(state)
    raw = env.base_env._step(base_in)  # frame t + 1 as the simulator renders it, before any transform
    encoder, actor = method.policy.encoder, method.policy.actor
    actor.generator = torch.Generator().manual_seed(0)

    def transforms() -> TensorDictBase:
        # What TransformedEnv.step applies to each new frame (the history is updated in place).
        return env.transform._step(base_in, raw.clone())

    def chunk(observation: TensorDictBase) -> None:
        with torch.inference_mode():
            actor(encoder(observation.select(*encoder.in_keys).unsqueeze(0)))

    return {
        "robosuite step (physics + render)": lambda: env.base_env._step(base_in),
        "observation transforms": transforms,
        "control step (transforms + chunk)": lambda: chunk(transforms()),
    }


def ratio_cells(timing: Timing, baseline: Timing) -> str:
    ratio = timing / baseline
    return f"{ratio.cpu_ms:.2f} / {ratio.wall_ms:.2f}"


def ms_cells(timing: Timing) -> str:
    return f"{timing.cpu_ms:.1f} / {timing.wall_ms:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--data", help="an existing Lift demo dataset (else 2 demos are collected)")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    root = args.data or tempfile.mkdtemp(prefix="dp4rl-bench-")
    overrides = [f"preset={args.preset}", f"data.root={root}", *args.overrides]
    if not args.data:
        overrides.append("data.num_demos=2")
    dp3, dp4 = build("dp3", overrides), build("dp4", overrides)
    before = build("dp4", [*overrides, *BEFORE])
    params = {m.name: sum(p.numel() for p in m.policy.modules().parameters()) / 1e6 for m in (dp3, dp4)}
    print(f"preset={args.preset}, batch {dp4.cfg.preset.batch_size}, one thread; ms as CPU / wall, medians of "
          f"{args.repeats} interleaved rounds\n")

    # The torch-rasterizer row renders as the CPU default did before the compiled one; the bf16 row
    # runs the voxel UNet under the opt-in bfloat16 autocast (encoder.voxel_bf16).
    runs = {
        "dp3": (dp3, True, "auto"),
        "dp4, deformation warm-up": (dp4, False, "auto"),
        "dp4, after warm-up": (dp4, True, "auto"),
        "dp4, after warm-up, torch rasterizer": (dp4, True, "torch"),
        "dp4, after warm-up, bf16 voxel UNet": (dp4, True, "auto", True),
        "dp4, after warm-up, " + BEFORE_LABEL: (before, True, "auto"),
    }
    print(load_average())
    updates = time_interleaved({name: update_fn(*run) for name, run in runs.items()}, repeats=args.repeats)
    print_table(
        ("update", "policy params (M)", "update ms", "/ dp3 update"),
        [(name, f"{params[method.name]:.2f}", ms_cells(updates[name]), ratio_cells(updates[name], updates["dp3"]))
         for name, (method, *_) in runs.items()],
    )
    print(f"\n{load_average()}\n")

    watches = {name: Stopwatch() for name in runs}
    for round_ in range(args.repeats + 2):
        for name, (method, *phase) in runs.items():
            watch = watches[name] if round_ >= 2 else Stopwatch()  # two untimed warm-up rounds
            watch.next_round()
            update_in_parts(method, watch, *phase)
    parts = {name: watch.medians() for name, watch in watches.items()}
    names = list(dict.fromkeys(part for medians in parts.values() for part in medians))
    rows = [(part, *(ms_cells(parts[run][part]) if part in parts[run] else "-" for run in runs)) for part in names]
    sums = {run: Timing(sum(t.cpu_ms for t in parts[run].values()), sum(t.wall_ms for t in parts[run].values()))
            for run in runs}
    rows.append(("sum of the parts", *(ms_cells(sums[run]) for run in runs)))
    rows.append(("whole update (table above)", *(ms_cells(updates[run]) for run in runs)))
    print("Parts of an update, ms (CPU / wall)\n")
    print_table(("part", *runs), rows)
    print(f"\n{load_average()}\n")

    set_phase(dp4, True, "auto")  # the policy as trained by default: float32 voxel UNet
    chunks = time_interleaved(
        {"dp3": chunk_fn(dp3), "dp4": chunk_fn(dp4), BEFORE_MATRICES: chunk_fn(dp3, sampling_matrices=False)},
        repeats=args.repeats,
    )
    controls = {m.name: control_fns(m) for m in (dp3, dp4)}
    steps = time_interleaved(
        {f"{name}: {part}": fn for name, fns in controls.items() for part, fn in fns.items()}, repeats=args.repeats
    )
    rows = [(*name.split(", ", 1), ms_cells(t)) if name == BEFORE_MATRICES else
            (name, "action chunk, B=1, DDIM 10", ms_cells(t)) for name, t in chunks.items()]
    rows += [(*name.split(": "), ms_cells(t)) for name, t in steps.items()]
    print("Inference at batch 1, ms (CPU / wall)\n")
    print_table(("policy", "what", "ms"), sorted(rows, key=lambda row: row[0]))
    print(f"\ndp4 chunk - dp3 chunk: {chunks['dp4'].cpu_ms - chunks['dp3'].cpu_ms:.1f} ms CPU (target <= 3); "
          f"dp3 chunk {chunks['dp3'].cpu_ms:.1f} ms CPU (target <= 25)")
    print(load_average())


if __name__ == "__main__":
    main()
