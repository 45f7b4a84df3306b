"""A Python controller that asks the JM2D service for plans under the keep-out constraint of
keep_out_disc.py (a Python evaluator), with and without the disc, and reports where the plans
land.

    python client/python/examples/controller.py                  # starts the service itself
    python client/python/examples/controller.py --connect keep-out-demo   # or uses a running one
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import jm2d
from jm2d import testing

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from keep_out_disc import keep_out_context  # noqa: E402

SAMPLER = {"steps": 15, "n_chains": 32, "n_k": 16, "chain_block": 32}
DISC = ((0.5, -0.4), 0.35)  # over the planner's stronger mode


def report(label, plan, center, radius):
    inside = np.linalg.norm(plan.x - np.asarray(center), axis=1) < radius
    left = plan.x[:, 0] < 0
    print(
        f"{label:<22} {plan.particles} plans: {int(inside.sum()):2d} inside the disc, "
        f"{int(left.sum()):2d} in the left mode, {int(plan.feasible.sum()):2d} feasible, "
        f"repairs {sorted(set(plan.repair))}"
    )


def run(client, particles, seed):
    center, radius = DISC
    for label, r in [("no keep-out disc", 0.0), (f"keep-out disc r={radius}", radius)]:
        ctx = keep_out_context(center, r)
        t0 = time.perf_counter()
        plan = client.plan(
            seed=seed, k_dim=2, context=ctx, particles=particles, config=SAMPLER, timeout=30.0
        )
        ms = (time.perf_counter() - t0) * 1e3
        report(label, plan, center, radius)
        print(f"{'':<22} first plan x = {plan.x[0]}, k = {plan.k[0]}  ({ms:.0f} ms)")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--connect", metavar="NAME", help="use the running service NAME")
    p.add_argument("--particles", type=int, default=16)
    p.add_argument("--seed", type=int, default=7)
    a = p.parse_args()
    if a.connect:
        run(jm2d.Client(a.connect), a.particles, a.seed)
        return
    name = testing.unique_name("keep-out")
    cfg = testing.service_config(
        name,
        testing.python_evaluator(HERE / "keep_out_disc.py"),
        model=str(HERE / "two_modes.toml"),
    )
    with jm2d.ServiceProcess(
        testing.binary("jm2d-service"), cfg, env={"JM2D_LOG": "warn,iceoryx2_bb_loggers=error"}
    ) as svc:
        print(f"service `{svc.name}` (pid {svc.pid}) with the Python evaluator keep_out_disc.py")
        run(jm2d.Client(svc.name), a.particles, a.seed)


if __name__ == "__main__":
    main()
