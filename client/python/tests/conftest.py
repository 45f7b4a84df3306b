"""Fixtures of the Python package's tests: they start the real service binary (built by
`cargo build --release --workspace --bins`) with Rust or Python evaluators."""

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

import jm2d
from jm2d import testing

HERE = Path(__file__).resolve().parent
DEMO_SCRIPT = HERE / "demo_potential.py"

# Quiet children: warnings only (their stderr is not captured).
ENV = {"JM2D_LOG": os.environ.get("JM2D_TEST_LOG", "warn,iceoryx2_bb_loggers=error")}

SMALL = {"steps": 8, "n_chains": 12, "n_k": 10, "chain_block": 4}
# Long enough that a SIGKILL lands mid-job (about 1 s per plan on one denoiser).
HEAVY = {"steps": 25, "n_chains": 128, "n_k": 32, "chain_block": 8}


def demo_ctx(target=0.2, x_limit=0.3):
    """Demo context over the GMM model's x ∈ R^2, k ∈ R^2; x_limit cuts one mode (infeasible
    pairs), k_max bounds k."""
    return jm2d.demo_context(
        x_dim=2, k_dim=2, target=target, lambda_=0.5, k_max=1.5, x_limit=x_limit
    )


def python_demo(mode="out"):
    return testing.python_evaluator(str(DEMO_SCRIPT), "--mode", mode)


@pytest.fixture
def start_service():
    """start_service(test_name, evaluator_command, **config) -> (ServiceProcess, name)."""
    started = []

    def start(test, evaluator, **extra):
        name = testing.unique_name(test)
        cfg = testing.service_config(name, evaluator, **extra)
        svc = jm2d.ServiceProcess(
            testing.binary("jm2d-service"), cfg, ready_timeout=60.0, env=ENV
        )
        started.append((svc, cfg["denoiser"]["command"][-1]))
        return svc, name

    yield start
    for svc, model in started:
        svc.shutdown()
        Path(model).unlink(missing_ok=True)


def rust_plan(name, seed, particles, context, config, k_dim=2, timeout_s=60.0):
    """The Rust client's plan (tests/src/bin/jm2d-test-plan.rs) as its bit-level JSON."""
    order = {
        "service": name,
        "seed": seed,
        "particles": particles,
        "cond": [],
        "k_dim": k_dim,
        "context_hex": context.hex(),
        "config": config,
        "timeout_s": timeout_s,
    }
    r = subprocess.run(
        [testing.binary("jm2d-test-plan")],
        input=json.dumps(order),
        capture_output=True,
        text=True,
        timeout=timeout_s + 30,
    )
    assert r.returncode == 0, f"jm2d-test-plan failed: {r.stdout} {r.stderr}"
    return json.loads(r.stdout)


def plan_bits(plan):
    """A Python plan in the same bit-level form as `rust_plan`."""
    names = {"none": "None", "best_k": "BestK", "best_pair": "BestPair", "failed": "Failed"}
    return {
        "x_bits": plan.x.reshape(-1).view("<u4").tolist(),
        "k_bits": plan.k.reshape(-1).view("<u4").tolist(),
        "log_weight_bits": plan.log_weight.view("<u8").tolist(),
        "repair": [names[r] for r in plan.repair],
        "x_dim": plan.x.shape[1],
        "k_dim": plan.k.shape[1],
    }


def evaluator_of(status):
    [w] = [w for w in status["workers"] if w["pool"] == "evaluator"]
    return w


def wait_until(pred, what, timeout=20.0, every=0.02, show=None):
    """Polls `pred` until it returns something true; on timeout the assertion shows `show()`
    (e.g. the service's status)."""
    t0 = time.monotonic()
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() - t0 >= timeout:
            detail = show() if show else None
            raise AssertionError(f"timed out after {timeout} s waiting for {what}: {detail}")
        time.sleep(every)
