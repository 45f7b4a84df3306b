"""The Python package against the real service: plans equal the Rust client's bit for bit, a
Python evaluator serves the same plans as the Rust one, and failures are reported like a Rust
worker's."""

import os
import signal
import time

import numpy as np
import pytest

import jm2d
from jm2d import testing
from conftest import (
    HEAVY,
    SMALL,
    demo_ctx,
    evaluator_of,
    plan_bits,
    python_demo,
    rust_plan,
    wait_until,
)


def test_python_client_plan_equals_rust_client_plan_bitwise(start_service):
    _, name = start_service("bitwise", testing.RUST_DEMO_EVALUATOR)
    client = jm2d.Client(name)
    ctx = demo_ctx()
    for seed, particles in [(3, 1), (11, 3)]:
        plan = client.plan(
            seed=seed, k_dim=2, context=ctx, particles=particles, config=SMALL, timeout=60
        )
        assert plan.x.dtype == np.float32 and plan.x.shape == (particles, 2)
        assert plan.k.dtype == np.float32 and plan.k.shape == (particles, 2)
        assert plan.log_weight.dtype == np.float64 and plan.log_weight.shape == (particles,)
        assert len(plan.repair) == particles
        assert len(plan.steps["ess_mean"]) == SMALL["steps"]
        assert plan_bits(plan) == rust_plan(name, seed, particles, ctx, SMALL), f"seed {seed}"
    # The non-blocking path gives the same plan.
    t = client.submit(seed=3, k_dim=2, context=ctx, particles=1, config=SMALL, timeout=60)
    got = client.wait(t)
    assert plan_bits(got) == rust_plan(name, 3, 1, ctx, SMALL)
    t = client.submit(seed=3, k_dim=2, context=ctx, particles=1, config=SMALL, timeout=60)
    polled = wait_until(lambda: client.poll(t), "poll")
    assert plan_bits(polled) == plan_bits(got)


@pytest.mark.parametrize("mode", ["out", "return"])
def test_python_demo_evaluator_gives_the_rust_demo_evaluators_plan(start_service, mode):
    _, rust_name = start_service(f"demo-rust-{mode}", testing.RUST_DEMO_EVALUATOR)
    _, py_name = start_service(f"demo-py-{mode}", python_demo(mode))
    rust, py = jm2d.Client(rust_name), jm2d.Client(py_name)
    ctx = demo_ctx()
    infeasible_seen = False
    for seed in [1, 2, 5]:
        a = rust.plan(seed=seed, k_dim=2, context=ctx, particles=4, config=SMALL, timeout=60)
        b = py.plan(seed=seed, k_dim=2, context=ctx, particles=4, config=SMALL, timeout=60)
        assert plan_bits(a) == plan_bits(b), f"seed {seed}"
        assert np.isfinite(a.log_weight).any(), "the demo scenario should have feasible plans"
        infeasible_seen |= min(a.steps["feasible_share"]) < 1.0
    assert infeasible_seen, "x_limit should make some pairs infeasible (-inf log-weights)"
    status = py.status()
    assert evaluator_of(status)["jobs_done"] > 0


def test_exception_in_log_weights_fails_the_request_with_its_message_and_restarts_the_worker(
    start_service,
):
    svc, name = start_service("raise", python_demo("faulty"))
    client = jm2d.Client(name)
    good = demo_ctx()
    reference = client.plan(seed=4, k_dim=2, context=good, particles=2, config=SMALL, timeout=60)
    before = evaluator_of(client.status())
    with pytest.raises(jm2d.PlanFailedError) as e:
        client.plan(seed=4, k_dim=2, context=demo_ctx(target=999.0), config=SMALL, timeout=60)
    msg = str(e.value)
    assert "RuntimeError: boom from python: target 999.0 is out of range" in msg, msg
    assert isinstance(e.value, jm2d.Jm2dError)
    # The worker exits after replying and the supervisor starts a fresh one.
    after = wait_until(
        lambda: (
            w
            if (w := evaluator_of(client.status()))["restarts"] > before["restarts"]
            and w["state"] == "idle"
            else None
        ),
        "the evaluator's restart",
        show=lambda: client.status()["workers"],
    )
    assert after["restarts"] == before["restarts"] + 1
    assert after["pid"] != before["pid"]
    # And the service answers again, the same plan as before.
    again = client.plan(seed=4, k_dim=2, context=good, particles=2, config=SMALL, timeout=60)
    assert plan_bits(again) == plan_bits(reference)


def test_a_sigkilled_python_worker_is_restarted_and_the_request_still_answered(start_service):
    _, rust_name = start_service("kill-ref", testing.RUST_DEMO_EVALUATOR)
    _, name = start_service("kill", python_demo("out"))
    ctx = demo_ctx()
    reference = plan_bits(
        jm2d.Client(rust_name).plan(
            seed=5, k_dim=2, context=ctx, particles=4, config=HEAVY, timeout=60
        )
    )
    client = jm2d.Client(name)
    redispatched = False
    # A "busy" evaluator may finish its short job before the SIGKILL lands: then nothing is
    # re-dispatched. Repeat (each kill must still give the right plan and one restart).
    for _attempt in range(5):
        before_status = client.status()
        before = evaluator_of(before_status)
        t = client.submit(seed=5, k_dim=2, context=ctx, particles=4, config=HEAVY, timeout=60)
        wait_until(lambda: evaluator_of(client.status())["state"] == "busy", "a busy evaluator",
                   every=0.0)
        os.kill(before["pid"], signal.SIGKILL)
        plan = client.wait(t)
        assert plan_bits(plan) == reference, "the plan after the kill"
        after = wait_until(
            lambda: (
                w
                if (w := evaluator_of(client.status()))["restarts"] > before["restarts"]
                and w["state"] == "idle"
                else None
            ),
            "the evaluator's restart",
            show=lambda: client.status()["workers"],
        )
        assert after["restarts"] == before["restarts"] + 1
        assert after["pid"] != before["pid"]
        if client.status()["jobs_redispatched"] > before_status["jobs_redispatched"]:
            redispatched = True
            break
    assert redispatched, "the killed Python evaluator's job was re-dispatched"
    again = client.plan(seed=5, k_dim=2, context=ctx, particles=4, config=HEAVY, timeout=60)
    assert plan_bits(again) == reference


def test_a_python_worker_that_keeps_a_shared_memory_view_is_replaced(start_service):
    _, name = start_service("keep-view", python_demo("keep-view"), max_job_attempts=2)
    client = jm2d.Client(name)
    before = evaluator_of(client.status())
    with pytest.raises(jm2d.PlanFailedError):
        client.plan(seed=1, k_dim=2, context=demo_ctx(target=999.0), config=SMALL, timeout=60)
    after = wait_until(
        lambda: (
            w
            if (w := evaluator_of(client.status()))["restarts"] >= before["restarts"] + 2
            and w["state"] == "idle"
            else None
        ),
        "the evaluator's restarts",
        show=lambda: client.status()["workers"],
    )
    assert after["pid"] != before["pid"]
    # A context that keeps nothing is served normally.
    plan = client.plan(seed=1, k_dim=2, context=demo_ctx(), config=SMALL, timeout=60)
    assert plan.particles == 1


def test_errors_are_typed_and_carry_the_rust_message(start_service):
    with pytest.raises(jm2d.NoServiceError) as e:
        jm2d.Client(testing.unique_name("nobody-home"))
    assert "nobody-home" in str(e.value)
    assert isinstance(e.value, jm2d.ServiceGoneError)

    _, name = start_service("errors", testing.RUST_DEMO_EVALUATOR)
    client = jm2d.Client(name)
    ctx = demo_ctx()
    with pytest.raises(jm2d.RejectedError) as e:
        client.plan(seed=1, k_dim=2, context=ctx, config={**SMALL, "n_chains": 0}, timeout=10)
    assert "n_chains" in str(e.value)
    with pytest.raises(jm2d.RejectedError) as e:
        client.plan(seed=1, k_dim=2, context=ctx, particles=100000, config=SMALL, timeout=10)
    assert "particles" in str(e.value)
    with pytest.raises(ValueError) as e:
        client.plan(seed=1, k_dim=2, context=ctx, config={"no_such_key": 1}, timeout=10)
    assert "no_such_key" in str(e.value)
    slow = {"steps": 25, "n_chains": 256, "n_k": 64, "chain_block": 8}
    t0 = time.monotonic()
    with pytest.raises(jm2d.DeadlineError):
        client.plan(seed=9, k_dim=2, context=ctx, particles=8, config=slow, timeout=0.03)
    assert time.monotonic() - t0 < 2.0
    # The service carries on.
    assert client.plan(seed=1, k_dim=2, context=ctx, config=SMALL, timeout=60).particles == 1


def test_service_gone_is_a_typed_error(start_service):
    svc, name = start_service("gone", testing.RUST_DEMO_EVALUATOR)
    client = jm2d.Client(name)
    ctx = demo_ctx()
    t = client.submit(seed=9, k_dim=2, context=ctx, particles=8, config=HEAVY, timeout=60)
    os.kill(svc.pid, signal.SIGKILL)
    with pytest.raises(jm2d.ServiceGoneError):
        client.wait(t, timeout=30)


def test_contexts_round_trip():
    body = b'{"disc": [0.1, 0.2, 0.3]}'
    ctx = jm2d.encode_context(7, body)
    assert ctx[:4] == b"JM2C"
    assert jm2d.decode_context(7, ctx) == body
    with pytest.raises(ValueError, match="version 7"):
        jm2d.decode_context(8, ctx)
    d = jm2d.decode_demo_context(demo_ctx(target=0.25))
    assert d["x_dim"] == 2 and d["target"] == 0.25 and d["lambda_"] == 0.5
    with pytest.raises(ValueError, match="lambda"):
        jm2d.decode_demo_context(
            jm2d.demo_context(x_dim=2, k_dim=2, target=0, lambda_=-1, k_max=1, x_limit=1)
        )
