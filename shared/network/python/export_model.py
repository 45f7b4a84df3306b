#!/usr/bin/env python3
"""Write a jm2d-mlp-denoiser model file the way a PyTorch user would export one, plus reference
outputs, using only NumPy and safetensors (pip install numpy safetensors).

The network (see shared/network/FORMAT.md) is written here as a NumPy mirror of this module:

    class EpsNet(torch.nn.Module):
        def __init__(s, x_dim, cond_dim, hidden, blocks, temb):
            s.input = nn.Linear(x_dim + cond_dim + temb, hidden)
            s.blocks = nn.ModuleList(Block(hidden) for _ in range(blocks))  # .fc1, .fc2
            s.output = nn.Linear(hidden, x_dim)
        def forward(s, x, t, cond):
            h = s.input(torch.cat([x, cond, SinusoidalPosEmb(temb)(t)], -1))
            for b in s.blocks:
                h = h + b.fc2(F.silu(b.fc1(F.silu(h))))   # or F.mish (--activation mish)
            return s.output(F.silu(h))

so `safetensors.torch.save_file(net.state_dict(), path, metadata)` of that module writes the same
tensor names and shapes as this script. The reference JSON holds raw inputs, their min-max
normalisation and the ε output computed in float64.

Usage: export_model.py --out-dir DIR [--seed S] [--x-dim 6 --cond-dim 3 --hidden 32 --blocks 2
                        --time-embed-dim 16 --rows 9]
Writes DIR/model.safetensors and DIR/reference.json.
"""

import argparse
import json
import math
import os

import numpy as np
from safetensors.numpy import save_file


def sinusoidal(t, dim):
    """Diffusion Policy's SinusoidalPosEmb for integer timesteps t (shape [rows])."""
    half = dim // 2
    step = math.log(10000.0) / (half - 1)
    freqs = np.exp(np.arange(half, dtype=np.float64) * -step)
    arg = np.asarray(t, dtype=np.float64)[:, None] * freqs[None, :]
    # float32 like torch, then back to float64 for the reference arithmetic.
    return np.concatenate([np.sin(arg), np.cos(arg)], axis=-1).astype(np.float32).astype(np.float64)


def silu(v):
    return v / (1.0 + np.exp(-v))


def mish(v):
    return v * np.tanh(np.log1p(np.exp(v)))


def linear_init(rng, inp, out):
    """PyTorch's default nn.Linear init: U(-1/sqrt(in), 1/sqrt(in)) for weight and bias."""
    bound = 1.0 / math.sqrt(inp)
    w = rng.uniform(-bound, bound, size=(out, inp)).astype(np.float32)
    b = rng.uniform(-bound, bound, size=(out,)).astype(np.float32)
    return w, b


def normalize(v, lo, hi):
    """Diffusion Policy LinearNormalizer (limits mode, range_eps 1e-4) to [-1, 1]."""
    rng_ = hi - lo
    scale = np.where(rng_ < 1e-4, 1.0, 2.0 / np.where(rng_ < 1e-4, 1.0, rng_))
    offset = -1.0 - scale * lo
    return scale * v + offset


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out-dir", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--x-dim", type=int, default=6)
    ap.add_argument("--cond-dim", type=int, default=3)
    ap.add_argument("--hidden", type=int, default=32)
    ap.add_argument("--blocks", type=int, default=2)
    ap.add_argument("--time-embed-dim", type=int, default=16)
    ap.add_argument("--rows", type=int, default=9)
    ap.add_argument("--train-steps", type=int, default=100)
    ap.add_argument("--activation", choices=["silu", "mish"], default="silu")
    a = ap.parse_args()

    rng = np.random.default_rng(a.seed)
    in_dim = a.x_dim + a.cond_dim + a.time_embed_dim
    state = {}
    state["input.weight"], state["input.bias"] = linear_init(rng, in_dim, a.hidden)
    for i in range(a.blocks):
        for fc in ("fc1", "fc2"):
            w, b = linear_init(rng, a.hidden, a.hidden)
            state[f"blocks.{i}.{fc}.weight"], state[f"blocks.{i}.{fc}.bias"] = w, b
    state["output.weight"], state["output.bias"] = linear_init(rng, a.hidden, a.x_dim)

    x_min = rng.uniform(-3, 0, a.x_dim).astype(np.float32)
    x_max = (x_min + rng.uniform(0.5, 4, a.x_dim)).astype(np.float32)
    c_min = rng.uniform(-1, 0, a.cond_dim).astype(np.float32)
    c_max = (c_min + rng.uniform(0.5, 2, a.cond_dim)).astype(np.float32)
    if a.cond_dim > 0:
        c_max[0] = c_min[0]  # a constant condition dimension exercises range_eps
    metadata = {
        "format": "jm2d-mlp-denoiser",
        "format_version": "1",
        "architecture": json.dumps({
            "x_dim": a.x_dim, "cond_dim": a.cond_dim, "hidden": a.hidden, "blocks": a.blocks,
            "time_embed_dim": a.time_embed_dim, "activation": a.activation,
        }),
        "schedule": json.dumps({"kind": "cosine", "train_steps": a.train_steps}),
        "normalization": json.dumps({
            "x": {"min": x_min.tolist(), "max": x_max.tolist()},
            "cond": {"min": c_min.tolist(), "max": c_max.tolist()},
        }),
        "training": json.dumps({"exported_by": "export_model.py", "seed": a.seed}),
    }
    os.makedirs(a.out_dir, exist_ok=True)
    save_file(state, os.path.join(a.out_dir, "model.safetensors"), metadata=metadata)

    # Reference: raw inputs -> normalised -> float64 forward.
    x_raw = rng.uniform(x_min - 0.5, x_max + 0.5, size=(a.rows, a.x_dim)).astype(np.float32)
    c_raw = rng.uniform(c_min - 0.5, c_max + 0.5, size=(a.rows, a.cond_dim)).astype(np.float32)
    t = rng.integers(0, a.train_steps, size=a.rows)
    t[0], t[-1] = 0, a.train_steps - 1
    f64 = {k: v.astype(np.float64) for k, v in state.items()}
    xn = normalize(x_raw.astype(np.float64), x_min.astype(np.float64), x_max.astype(np.float64))
    cn = normalize(c_raw.astype(np.float64), c_min.astype(np.float64), c_max.astype(np.float64))
    xn32, cn32 = xn.astype(np.float32), cn.astype(np.float32)
    z = np.concatenate([xn32.astype(np.float64), cn32.astype(np.float64),
                        sinusoidal(t, a.time_embed_dim)], axis=-1)
    lin = lambda name, v: v @ f64[name + ".weight"].T + f64[name + ".bias"]
    silu_ = silu if a.activation == "silu" else mish
    h = lin("input", z)
    for i in range(a.blocks):
        h = h + lin(f"blocks.{i}.fc2", silu_(lin(f"blocks.{i}.fc1", silu_(h))))
    eps = lin("output", silu_(h))
    ref = {
        "timesteps": t.tolist(),
        "x_raw": x_raw.tolist(), "cond_raw": c_raw.tolist(),
        "x_normalized": xn32.tolist(), "cond_normalized": cn32.tolist(),
        "eps": eps.tolist(),
    }
    with open(os.path.join(a.out_dir, "reference.json"), "w") as f:
        json.dump(ref, f)


if __name__ == "__main__":
    main()
