"""Policy cost: DiffusionActor inference latency (one chunk, batch 1, DDIM 10) and its train step.

Per UNet size (``down_dims``): parameters, the latency of ``DiffusionActor.sample`` for one action
chunk at batch 1 (target <= 25 ms on one thread for the ``cpu`` preset), and the time of one
``ActionDiffusionLoss`` forward+backward+AdamW step at the training batch size. AdamW is
``fused=True``: at these sizes the default per-tensor AdamW costs about as much as the forward and
backward together on one CPU thread (measured 89 ms vs 20 ms fused, for 14M parameters). The condition is
DP4's (``To * (64 + 64 + 64)`` = 384 with To=2), the action 7-D (OSC_POSE + gripper), H=4.

Wall times are medians after warm-up; on a shared machine they include waiting for a core, so the
table also gives the latency's CPU time and the load average at the start.

Run::

    OMP_NUM_THREADS=1 python benchmarks/policy.py                        # cpu-sized UNets
    OMP_NUM_THREADS=1 python benchmarks/policy.py --paper                # also the paper's UNet (latency)
    OMP_NUM_THREADS=1 python benchmarks/policy.py --dims 128,256,384 --batch 64
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from common import median_ms, print_table
from tensordict import TensorDict

from dp4rl.keys import ACTION_CHUNK, CONDITION
from dp4rl.modules.diffusion import ConditionalUnet1D, DiffusionActor
from dp4rl.objectives import ActionDiffusionLoss

CPU_CANDIDATES = ((64, 128, 256), (96, 192, 256), (128, 256, 384))
PAPER = (512, 1024, 2048)
LATENCY_TARGET_MS = 25.0


def measure(down_dims, *, cond_dim, action_dim, horizon, batch, repeats, train):
    torch.manual_seed(0)
    actor = DiffusionActor(ConditionalUnet1D(action_dim, cond_dim, down_dims=down_dims), horizon=horizon)
    params = sum(p.numel() for p in actor.parameters()) / 1e6
    cond = torch.randn(1, cond_dim)
    generator = torch.Generator().manual_seed(0)

    def act():
        with torch.inference_mode():  # as the recipe's evaluation runs the policy
            actor.sample(cond, generator=generator)

    latency = median_ms(act, repeats=repeats)
    latency_cpu = median_ms(act, repeats=repeats, clock=time.process_time)
    step = float("nan")
    if train:
        loss_fn = ActionDiffusionLoss(actor)
        optimizer = torch.optim.AdamW(actor.parameters(), lr=1e-4, fused=True)
        data = TensorDict(
            {CONDITION: torch.randn(batch, cond_dim), ACTION_CHUNK: torch.rand(batch, horizon, action_dim)},
            batch_size=[batch],
        )

        def train_step():
            optimizer.zero_grad()
            loss_fn(data)["loss_action"].backward()
            optimizer.step()

        step = median_ms(train_step, repeats=max(3, repeats // 4), warmup=2)
    return params, latency, latency_cpu, step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", action="append", help="comma-separated down_dims; repeatable")
    parser.add_argument("--paper", action="store_true", help="add the paper's (512, 1024, 2048) UNet")
    parser.add_argument("--cond-dim", type=int, default=384)
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--batch", type=int, default=32, help="training batch size (the cpu preset's is 32)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--no-train", action="store_true", help="latency only")
    args = parser.parse_args()

    configs = [tuple(int(d) for d in dims.split(",")) for dims in args.dims] if args.dims else list(CPU_CANDIDATES)
    if args.paper:
        configs.append(PAPER)
    rows = []
    for down_dims in configs:
        params, latency, latency_cpu, step = measure(
            down_dims,
            cond_dim=args.cond_dim,
            action_dim=args.action_dim,
            horizon=args.horizon,
            batch=args.batch,
            repeats=args.repeats if down_dims != PAPER else 3,
            # The paper's train step needs ~4 GB (weights, grads, AdamW state) and minutes here.
            train=not args.no_train and down_dims != PAPER,
        )
        rows.append(
            [
                str(down_dims),
                f"{params:.1f}",
                f"{latency:.1f}",
                f"{latency_cpu:.1f}",
                "yes" if latency <= LATENCY_TARGET_MS else "no",
                f"{step:.0f}",
            ]
        )
    load = os.getloadavg()[0]
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), H={args.horizon}, C={args.cond_dim}, "
        f"A={args.action_dim}; load average {load:.1f} on {os.cpu_count()} cores"
    )
    print_table(
        [
            "down_dims",
            "params (M)",
            "chunk latency, B=1, DDIM 10 (ms)",
            "its CPU time (ms)",
            f"<= {LATENCY_TARGET_MS:.0f} ms",
            f"actor train step, B={args.batch} (ms)",
        ],
        rows,
    )


if __name__ == "__main__":
    main()
