# The PyTorch reference for `fovea bench net`, with the widths of the network as options
# (--channels, --dense), so that quick.yaml's narrower network is compared too; the defaults
# are the paper's widths. Used by `make bench-net`.
"""PyTorch reference for fovea's training-step benchmark.

Builds the paper's CNN (three 3x3 'same' convolutions with 32/64/128 filters, each followed by
ReLU and 2x2 max pooling, dense 256 and 128 with ReLU and dropout 0.5, one output per action)
and times, on the CPU:
  infer_b1    greedy forward of one frame
  forward_b   forward of a batch
  train_step  one DQN step: target-network forward on next states, online forward, Huber loss
              on the taken actions, backward, Adam update
Each case prints one JSON line:
  {"framework": "torch", "case": ..., "resolution": R, "batch": B, "actions": A,
   "threads": T, "params": P, "median_ms": ..., "min_ms": ..., "max_ms": ..., "n": N}

Set-up (once, a few GB):  python3 -m venv .venv-bench && .venv-bench/bin/pip install torch
Run:  .venv-bench/bin/python bench/torch_net.py --resolution 128 --threads 2
"""
import argparse
import json
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class PaperCnn(nn.Module):
    def __init__(self, resolution: int, actions: int, channels=(32, 64, 128), dense=(256, 128)):
        super().__init__()
        c1, c2, c3 = channels
        d1, d2 = dense
        self.c1 = nn.Conv2d(3, c1, 3, padding=1)
        self.c2 = nn.Conv2d(c1, c2, 3, padding=1)
        self.c3 = nn.Conv2d(c2, c3, 3, padding=1)
        side = resolution // 8
        self.d1 = nn.Linear(side * side * c3, d1)
        self.d2 = nn.Linear(d1, d2)
        self.out = nn.Linear(d2, actions)
        self.drop = nn.Dropout(0.5)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.c1(x)), 2)
        x = F.max_pool2d(F.relu(self.c2(x)), 2)
        x = F.max_pool2d(F.relu(self.c3(x)), 2)
        x = torch.flatten(x, 1)
        x = self.drop(F.relu(self.d1(x)))
        x = self.drop(F.relu(self.d2(x)))
        return self.out(x)


def timed(fn, warmup, iters):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--actions", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--cases", default="infer_b1,forward_b,train_step")
    p.add_argument("--layout", choices=["channels_last", "nchw"], default="channels_last",
                   help="memory layout; channels_last is PyTorch's fastest on CPU")
    p.add_argument("--channels", default="32,64,128",
                   help="filters of the three convolutions (fovea: quick.yaml uses 16,32,64)")
    p.add_argument("--dense", default="256,128",
                   help="widths of the two dense layers (fovea: quick.yaml uses 128,64)")
    p.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32",
                   help="bf16: forward passes under CPU autocast (oneDNN uses AMX where the CPU has it)")
    a = p.parse_args()
    import contextlib
    amp = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if a.dtype == "bf16" else contextlib.nullcontext

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    r, b = a.resolution, a.batch
    fmt = torch.channels_last if a.layout == "channels_last" else torch.contiguous_format
    widths = dict(channels=tuple(int(x) for x in a.channels.split(",")),
                  dense=tuple(int(x) for x in a.dense.split(",")))
    online = PaperCnn(r, a.actions, **widths).to(memory_format=fmt)
    target = PaperCnn(r, a.actions, **widths).to(memory_format=fmt)
    target.load_state_dict(online.state_dict())
    target.eval()
    params = sum(t.numel() for t in online.parameters())
    opt = torch.optim.Adam(online.parameters(), lr=1e-4)

    states = torch.rand(b, 3, r, r).to(memory_format=fmt)
    next_states = torch.rand(b, 3, r, r).to(memory_format=fmt)
    actions = torch.arange(b) % a.actions
    rewards = -torch.rand(b)
    not_done = torch.ones(b)
    one = torch.rand(1, 3, r, r).to(memory_format=fmt)

    def infer_b1():
        with torch.inference_mode(), amp():
            online.eval()
            float(online(one).argmax())

    def forward_b():
        with torch.inference_mode(), amp():
            online.eval()
            float(online(states).sum())

    def train_step():
        online.train()
        with torch.no_grad(), amp():
            y = rewards + 0.99 * not_done * target(next_states).float().max(1).values
        with amp():
            q = online(states).float().gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = F.smooth_l1_loss(q, y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        float(loss.detach())

    cases = {"infer_b1": (infer_b1, 1), "forward_b": (forward_b, b), "train_step": (train_step, b)}
    for name in a.cases.split(","):
        fn, batch = cases[name]
        iters = a.iters * 5 if name == "infer_b1" else a.iters
        ms = timed(fn, a.warmup, iters)
        print(json.dumps({
            "framework": "torch", "case": name, "resolution": r, "batch": batch,
            "actions": a.actions, "threads": a.threads, "params": params, "layout": a.layout, "dtype": a.dtype,
            "median_ms": round(statistics.median(ms), 3), "min_ms": round(min(ms), 3),
            "max_ms": round(max(ms), 3), "n": len(ms),
        }), flush=True)


if __name__ == "__main__":
    main()
