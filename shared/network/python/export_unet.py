#!/usr/bin/env python3
"""Write a jm2d-unet-denoiser model file from a PyTorch ConditionalUnet1D state dict
(pip install numpy safetensors; PyTorch itself is not needed here).

In the training script, after training:

    np.savez("unet.npz", **{k: v.detach().cpu().numpy() for k, v in net.state_dict().items()})

then

    export_unet.py --state-dict unet.npz --arch arch.json --norm norm.json --out model.safetensors

arch.json: {"horizon": 8, "transition_dim": 6, "cond_dim": 0, "down_dims": [32, 64, 128],
            "kernel_size": 5, "n_groups": 8, "time_embed_dim": 32, "film_scale": true}
           (film_scale = the module's cond_predict_scale)
norm.json: {"x": {"min": [...], "max": [...]}, "cond": {"min": [...], "max": [...]}} over
           x_dim = horizon × transition_dim and cond_dim values (Diffusion Policy's
           LinearNormalizer limits), or --identity-norm.
The tensor names and shapes are ConditionalUnet1D's own (see shared/network/FORMAT.md); the Rust
loader checks every one of them and names the first that is missing, extra or misshapen.
"""

import argparse
import json

import numpy as np
from safetensors.numpy import save_file


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--state-dict", required=True, help=".npz of the module's state_dict")
    p.add_argument("--arch", required=True, help="architecture JSON file")
    p.add_argument("--norm", help="normalisation JSON file")
    p.add_argument("--identity-norm", action="store_true", help="data already in [-1, 1]")
    p.add_argument("--train-steps", type=int, default=100, help="squaredcos_cap_v2 training steps T")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    with open(a.arch) as f:
        arch = json.load(f)
    x_dim = arch["horizon"] * arch["transition_dim"]
    cond_dim = arch["cond_dim"]
    if a.identity_norm == bool(a.norm):
        raise SystemExit("give exactly one of --norm FILE and --identity-norm")
    if a.norm:
        with open(a.norm) as f:
            norm = json.load(f)
    else:
        norm = {"x": {"min": [-1.0] * x_dim, "max": [1.0] * x_dim},
                "cond": {"min": [-1.0] * cond_dim, "max": [1.0] * cond_dim}}
    tensors = {}
    for name, v in np.load(a.state_dict).items():
        if v.dtype not in (np.float32, np.float64):
            raise SystemExit(f"tensor {name}: dtype {v.dtype}, expected float32 or float64")
        if not np.all(np.isfinite(v)):
            raise SystemExit(f"tensor {name}: holds a non-finite value")
        tensors[name] = np.ascontiguousarray(v.astype(np.float32))
    metadata = {
        "format": "jm2d-unet-denoiser",
        "format_version": "1",
        "architecture": json.dumps(arch),
        "schedule": json.dumps({"kind": "cosine", "train_steps": a.train_steps}),
        "normalization": json.dumps(norm),
        "training": json.dumps({"exported_by": "export_unet.py", "state_dict": a.state_dict}),
    }
    save_file(tensors, a.out, metadata=metadata)


if __name__ == "__main__":
    main()
