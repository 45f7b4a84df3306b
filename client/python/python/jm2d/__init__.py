"""jm2d: Python client and potential-evaluator workers of the JM2D sampling service.

Everything that speaks to the service is the Rust client crate (``jm2d-client``), compiled into
``jm2d._native``: there is one implementation of the wire protocol and of the worker harness.

Controller side::

    import jm2d
    client = jm2d.Client("default")                     # NoServiceError if none runs
    plan = client.plan(seed=1, k_dim=2, context=ctx, particles=4, timeout=2.0)
    plan.x, plan.k, plan.log_weight, plan.repair        # NumPy arrays / list of str

Evaluator side (a script the service's supervisor starts from
``[evaluator] command = ["python3", "my_potential.py"]``)::

    class MyPotential(jm2d.Evaluator):
        def __init__(self, context: bytes):             # once per scenario context
            self.x_dim, self.k_dim = 2, 2
        def log_weights(self, xs, ks):                   # xs (nx, x_dim), ks (nk, k_dim) float32
            return ...                                   # (nx, nk) float64, -inf: infeasible
    if __name__ == "__main__":
        MyPotential.serve()
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
from typing import Any, Callable, Optional, Sequence

import numpy as np

from . import _native
from ._native import (
    PROTOCOL_VERSION,
    DeadlineError,
    Jm2dError,
    NoServiceError,
    PlanFailedError,
    RejectedError,
    ServiceGoneError,
    ServiceProcess,
    decode_context,
    decode_demo_context,
    demo_context,
    encode_context,
)

__all__ = [
    "Client",
    "Plan",
    "Evaluator",
    "ServiceProcess",
    "serve_evaluator",
    "parse_worker_args",
    "WorkerArgs",
    "Jm2dError",
    "RejectedError",
    "DeadlineError",
    "ServiceGoneError",
    "NoServiceError",
    "PlanFailedError",
    "demo_context",
    "decode_demo_context",
    "encode_context",
    "decode_context",
    "PROTOCOL_VERSION",
]


@dataclasses.dataclass(frozen=True)
class Plan:
    """B joint samples of one plan request.

    x: (B, x_dim) float32 plans x_0; k: (B, k_dim) float32 model-based variables k_0;
    log_weight: (B,) float64 ℓ(x_0, k_0) (-inf: infeasible); repair: per sample, how a final
    V = 0 was handled ("none", "best_k", "best_pair", "failed"); steps: per outer step
    diagnostics, a dict of arrays (step, ess_mean, ess_min, feasible_share, fallback_particles).
    """

    x: np.ndarray
    k: np.ndarray
    log_weight: np.ndarray
    repair: list
    steps: dict

    @property
    def feasible(self) -> np.ndarray:
        """(B,) bool: V(x_0, k_0) > 0."""
        return np.isfinite(self.log_weight)

    @property
    def particles(self) -> int:
        return int(self.log_weight.shape[0])

    @staticmethod
    def _of(d: dict) -> "Plan":
        return Plan(
            x=d["x"], k=d["k"], log_weight=d["log_weight"], repair=d["repair"], steps=d["steps"]
        )


class Client:
    """A connection to the JM2D service ``service_name``. Use it from the thread that made it.

    Errors are typed: ``NoServiceError`` (no such service), ``RejectedError`` (the message names
    the field and the limit), ``DeadlineError``, ``PlanFailedError`` (e.g. an evaluator's
    exception message), ``ServiceGoneError``; all subclasses of ``Jm2dError``.
    """

    def __init__(self, service_name: str):
        self._c = _native.Client(service_name)

    @property
    def service_name(self) -> str:
        return self._c.service_name

    def plan(
        self,
        *,
        seed: int,
        k_dim: int,
        context: bytes,
        particles: int = 1,
        cond: Optional[Sequence[float]] = None,
        config: Optional[dict] = None,
        timeout: float = 10.0,
    ) -> Plan:
        """Blocking plan with a deadline ``timeout`` seconds from now (the service stops working
        on the request once it has passed). ``config``: sampler settings (the keys of
        ``[sampler]`` in service.toml; None: the service's defaults). ``context``: the scenario
        context bytes the evaluator decodes."""
        return Plan._of(
            self._c.plan(
                seed=seed,
                k_dim=k_dim,
                context=context,
                particles=particles,
                cond=cond,
                config=config,
                timeout=timeout,
            )
        )

    def submit(
        self,
        *,
        seed: int,
        k_dim: int,
        context: bytes,
        particles: int = 1,
        cond: Optional[Sequence[float]] = None,
        config: Optional[dict] = None,
        timeout: Optional[float] = None,
    ) -> int:
        """Submits without waiting; returns a ticket for ``poll`` / ``wait``."""
        return self._c.submit(
            seed=seed,
            k_dim=k_dim,
            context=context,
            particles=particles,
            cond=cond,
            config=config,
            timeout=timeout,
        )

    def poll(self, ticket: int) -> Optional[Plan]:
        """The plan if ready, else None; raises the request's error once it has one."""
        d = self._c.poll(ticket)
        return None if d is None else Plan._of(d)

    def wait(self, ticket: int, timeout: Optional[float] = None) -> Plan:
        """Blocks (GIL released) until the plan arrives, its deadline or ``timeout`` passes."""
        return Plan._of(self._c.wait(ticket, timeout))

    def cancel(self, ticket: int) -> None:
        self._c.cancel(ticket)

    def outstanding(self) -> int:
        return self._c.outstanding()

    def status(self, timeout: float = 5.0) -> dict:
        """The service's status report (as ``jm2d-service status --json``)."""
        return self._c.status(timeout)

    def request_shutdown(self, timeout: float = 5.0) -> None:
        self._c.request_shutdown(timeout)


@dataclasses.dataclass(frozen=True)
class WorkerArgs:
    """What the supervisor appends to every worker's command line (``WorkerArgs`` in Rust)."""

    service_name: str
    worker_index: int
    event_id: int
    max_request_bytes: int = 64 << 20
    #: µs the worker polls for the next job before sleeping (the service's ``poll_spin_us``).
    poll_spin_us: int = 2000


def parse_worker_args(argv: Optional[Sequence[str]] = None) -> tuple[WorkerArgs, list]:
    """Parses ``--service-name --worker-index --event-id [--max-request-bytes] [--poll-spin-us]`` (the flags the
    supervisor appends, as the Rust workers do) from ``argv`` (default ``sys.argv[1:]``); returns
    them and the arguments that are not theirs (the script's own)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--service-name", required=True)
    p.add_argument("--worker-index", type=int, required=True)
    p.add_argument("--event-id", type=int, required=True)
    p.add_argument("--max-request-bytes", type=int, default=64 << 20)
    p.add_argument("--poll-spin-us", type=int, default=2000)
    ns, rest = p.parse_known_args(sys.argv[1:] if argv is None else list(argv))
    return (
        WorkerArgs(
            ns.service_name,
            ns.worker_index,
            ns.event_id,
            ns.max_request_bytes,
            ns.poll_spin_us,
        ),
        rest,
    )


def _takes_out(f: Callable) -> bool:
    try:
        params = inspect.signature(f).parameters
    except (TypeError, ValueError):
        return False
    return "out" in params


def _binder(factory: Callable[[bytes], Any]) -> Callable[[bytes], tuple]:
    """Turns ``factory(context) -> potential`` into the harness's ``bind(context) ->
    (x_dim, k_dim, call(xs, ks, out))``."""

    def bind(context: bytes) -> tuple:
        pot = factory(context)
        x_dim, k_dim = int(pot.x_dim), int(pot.k_dim)
        f = pot.log_weights
        if _takes_out(f):

            def call(xs, ks, out):
                r = f(xs, ks, out=out)
                if r is not None and r is not out:
                    _store(r, out)

        else:

            def call(xs, ks, out):
                _store(f(xs, ks), out)

        return x_dim, k_dim, call

    return bind


def _store(r, out: np.ndarray) -> None:
    r = np.asarray(r)
    if r.shape != out.shape:
        raise ValueError(
            f"log_weights returned an array of shape {r.shape}, expected {out.shape} (nx, nk)"
        )
    out[...] = r


def serve_evaluator(
    factory: Callable[[bytes], Any],
    argv: Optional[Sequence[str]] = None,
    *,
    restart_on_exception: bool = True,
) -> None:
    """Serves ``factory(context) -> potential`` as an evaluator worker until shutdown, with the
    worker arguments the supervisor passed in ``argv`` (default ``sys.argv[1:]``).

    A potential has int attributes ``x_dim`` and ``k_dim`` and a method ``log_weights(xs, ks)``
    returning the (nx, nk) log-weights, or ``log_weights(xs, ks, out)`` writing them into ``out``
    (then it may return None). ``xs`` / ``ks`` / ``out`` are NumPy views of the shared-memory job
    buffers, valid only during the call: copy what you keep (``np.array(xs)``); a worker that keeps
    a view exits (status 70) rather than let Python read recycled memory.

    An exception inside ``log_weights`` fails the job, and so the request, with
    ``"ExceptionType: message"``; then (``restart_on_exception``) the worker exits with status 1
    and the supervisor starts a fresh one. An exception in ``factory`` rejects the request as an
    undecodable context (the worker carries on), like a Rust factory's error.
    """
    args, _rest = parse_worker_args(argv)
    fatal = _native.serve_evaluator(
        _binder(factory),
        service_name=args.service_name,
        worker_index=args.worker_index,
        event_id=args.event_id,
        max_request_bytes=args.max_request_bytes,
        poll_spin_us=args.poll_spin_us,
        restart_on_exception=restart_on_exception,
    )
    if fatal is not None:
        print(f"jm2d evaluator: exiting after an exception for a fresh worker: {fatal}", file=sys.stderr)
        sys.exit(1)


class Evaluator:
    """Base class of a potential written in Python.

    A subclass is constructed once per scenario context (``__init__(self, context: bytes)``),
    must set ``self.x_dim`` and ``self.k_dim`` (or define them as class attributes), and implements
    ``log_weights(self, xs, ks) -> ndarray`` (nx, nk) — or ``log_weights(self, xs, ks, out)`` writing
    into the (nx, nk) float64 view ``out``. ``xs`` is (nx, x_dim) and ``ks`` (nk, k_dim), float32,
    read-only zero-copy views of shared memory valid only during the call. Return ``-np.inf`` for
    infeasible pairs; NaN fails the job.

    ``MyEvaluator.serve()`` runs it as a worker (the script the supervisor starts). Set the class
    attribute ``restart_on_exception = False`` to keep the worker alive after an exception in
    ``log_weights`` (the job still fails with its message).
    """

    x_dim: int
    k_dim: int
    restart_on_exception: bool = True

    def __init__(self, context: bytes):
        self.context = context

    def log_weights(self, xs: np.ndarray, ks: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError("subclasses of jm2d.Evaluator implement log_weights")

    @classmethod
    def serve(cls, argv: Optional[Sequence[str]] = None, **kwargs) -> None:
        """Serves this potential until shutdown; ``kwargs`` go to every ``__init__`` after the
        context."""
        serve_evaluator(
            lambda ctx: cls(ctx, **kwargs),
            argv,
            restart_on_exception=cls.restart_on_exception,
        )


def bench_harness(
    factory: Callable[[bytes], Any],
    context: bytes,
    nx: int,
    nk: int,
    iters: int,
    check: bool = True,
):
    """In-process cost of the evaluator harness (no IPC): µs per call of ``factory``'s potential
    through the job path (views, call, lease check) and of the Rust demo potential on the same
    demo payload (``context``: a demo context); ``check``: both must give bitwise equal
    log-weights. Returns (python_us, rust_us)."""
    return _native.bench_harness(_binder(factory), context, nx, nk, iters, check)
