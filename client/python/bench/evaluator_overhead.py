"""Per-job overhead of a Python potential evaluator against the Rust one, same payload.

    JM2D_BIN_DIR=target/release python client/python/bench/evaluator_overhead.py

1. In-process (no IPC): µs per log_weights call through the harness's job path (NumPy views of
   the buffers, the Python call, the lease check) for the NumPy demo potential and for a no-op
   Python potential, against the Rust demo potential, on the same nx × nk payloads.
2. Through the service: two services that differ only in their evaluator (`jm2d-service
   demo-evaluator` vs tests/demo_potential.py, which return bitwise equal plans); the plan
   latency difference divided by the evaluator jobs per plan is the Python evaluator's overhead
   per job, IPC included on both sides.
"""

import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import jm2d
from jm2d import testing

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from demo_potential import Demo  # noqa: E402


class NoOp(jm2d.Evaluator):
    def __init__(self, context):
        d = jm2d.decode_demo_context(context)
        self.x_dim, self.k_dim = d["x_dim"], d["k_dim"]

    def log_weights(self, xs, ks, out):
        out[...] = 0.0


def ctx(x_dim):
    return jm2d.demo_context(x_dim=x_dim, k_dim=2, target=0.2, lambda_=0.5, k_max=1.5, x_limit=0.3)


def in_process():
    print("1. in-process harness cost, µs per log_weights call (median of 5 runs)")
    print(f"{'nx x nk':>10} {'x_dim':>5} | {'Rust demo':>10} {'Py NumPy demo':>14} {'Py no-op':>9}")
    for nx, nk, xd in [(8, 10, 2), (32, 32, 2), (128, 128, 2), (128, 128, 64)]:
        iters = max(20, 20000 // (nx * nk // 64 + 1))
        c = ctx(xd)
        jm2d.bench_harness(Demo, c, nx, nk, iters)  # warm-up
        demo = [jm2d.bench_harness(Demo, c, nx, nk, iters) for _ in range(5)]
        noop = [jm2d.bench_harness(NoOp, c, nx, nk, iters, check=False)[0] for _ in range(5)]
        rust = statistics.median(r for _, r in demo)
        py = statistics.median(p for p, _ in demo)
        print(f"{f'{nx} x {nk}':>10} {xd:>5} | {rust:10.1f} {py:14.1f} {statistics.median(noop):9.1f}")


def gmm_model(x_dim):
    """Two isotropic modes in R^x_dim (the demo potential's x_limit cuts one)."""
    a = ", ".join(["0.5"] * x_dim)
    b = ", ".join(["-0.5"] * x_dim)
    return f"""train_steps = 100
[schedule]
kind = "cosine"
[[components]]
weight = 0.6
mean = [{a}]
std = 0.15
[[components]]
weight = 0.4
mean = [{b}]
std = 0.1
"""


def evaluator_jobs(client):
    return sum(w["jobs_done"] for w in client.status()["workers"] if w["pool"] == "evaluator")


def through_service(plans):
    print(f"\n2. through the service, 1 denoiser + 1 evaluator worker per service, {plans} plans "
          "each, Rust and Python requests interleaved (median plan latency)")
    print(f"{'setting':>34} | {'jobs/plan':>9} {'Rust ms':>8} {'Python ms':>9} | {'overhead µs/job':>14}")
    env = {"JM2D_LOG": "warn,iceoryx2_bb_loggers=error"}
    demo_script = HERE.parent / "tests" / "demo_potential.py"
    settings = [
        (2, {"steps": 10, "n_chains": 16, "n_k": 16, "chain_block": 16}, 1),
        (2, {"steps": 25, "n_chains": 32, "n_k": 32, "chain_block": 32}, 4),
        (64, {"steps": 10, "n_chains": 128, "n_k": 128, "chain_block": 128}, 1),
    ]
    for x_dim, cfg, particles in settings:
        services, clients = [], {}
        try:
            for which, evaluator in [
                ("rust", testing.RUST_DEMO_EVALUATOR),
                ("python", testing.python_evaluator(demo_script)),
            ]:
                name = testing.unique_name(f"bench-{which}-{x_dim}-{cfg['n_chains']}")
                model = testing.write_model(name, gmm_model(x_dim))
                scfg = testing.service_config(name, evaluator, model=model)
                svc = jm2d.ServiceProcess(testing.binary("jm2d-service"), scfg, env=env)
                services.append((svc, model))
                clients[which] = jm2d.Client(svc.name)
            kw = dict(k_dim=2, context=ctx(x_dim), particles=particles, config=cfg, timeout=60)
            for c in clients.values():  # warm-up: caches, first allocations
                for s in range(3):
                    c.plan(seed=s, **kw)
            j0 = {w: evaluator_jobs(c) for w, c in clients.items()}
            times = {w: [] for w in clients}
            bits = {w: [] for w in clients}
            for s in range(plans):
                for w, c in clients.items():
                    t0 = time.perf_counter()
                    p = c.plan(seed=100 + s, **kw)
                    times[w].append(time.perf_counter() - t0)
                    bits[w].append(p.x.tobytes() + p.k.tobytes() + p.log_weight.tobytes())
            jobs = {w: (evaluator_jobs(c) - j0[w]) / plans for w, c in clients.items()}
        finally:
            for svc, model in services:
                svc.shutdown()
                Path(model).unlink(missing_ok=True)
        assert bits["rust"] == bits["python"], "the Python and Rust demo evaluators disagree"
        assert jobs["rust"] == jobs["python"]
        tr, tp, jr = statistics.median(times["rust"]), statistics.median(times["python"]), jobs["rust"]
        label = f"x_dim {x_dim}, I={cfg['steps']} N={cfg['n_chains']} N_K={cfg['n_k']} B={particles}"
        print(f"{label:>34} | {jr:9.0f} {tr * 1e3:8.2f} {tp * 1e3:9.2f} | {(tp - tr) / jr * 1e6:14.1f}")


if __name__ == "__main__":
    in_process()
    through_service(int(os.environ.get("PLANS", "30")))
