"""The built-in demo potential (`jm2d-service demo-evaluator`, client/src/demo.rs) in NumPy,
served as an evaluator worker. It reproduces the Rust arithmetic operation for operation (f64
sums in the same order), so a service using it must return the Rust demo evaluator's plans bit
for bit.

    python3 demo_potential.py [--mode out|return|faulty|keep-view] <worker args from the supervisor>

- out (default): writes into the shared-memory ``out`` view;
- return: returns a new (nx, nk) array (the harness copies it into ``out``);
- faulty: like ``return``, but raises ``RuntimeError`` when the context's target is above 100;
- keep-view: like ``out``, but keeps a slice of ``xs`` when the target is above 100 (the
  harness must then exit the worker instead of letting Python keep shared memory).
"""

import argparse

import numpy as np

import jm2d


def demo_log_weights(c, xs, ks):
    """ℓ(x, k) of client/src/demo.rs, (nx, nk) float64, in the Rust evaluation order."""
    nx, xd = xs.shape
    nk, kd = ks.shape
    x = xs.astype(np.float64)
    k = ks.astype(np.float64)
    total = np.full(nx, -0.0)
    for col in range(xd):
        total = total + x[:, col]
    mean = total / xd if xd else np.zeros(nx)
    fit = np.full(nx, -0.0)
    for col in range(xd):
        d = x[:, col] - c.target
        fit = fit + d * d
    fit = fit / (2.0 * c.lam)
    x_ok = mean <= c.x_limit
    k_ok = np.all(np.abs(ks) <= c.k_max, axis=1)
    couple = np.full((nx, nk), -0.0)
    prior = np.full(nk, -0.0)
    for col in range(kd):
        d = k[None, :, col] - mean[:, None]
        couple = couple + d * d
        prior = prior + k[:, col] * k[:, col]
    value = -fit[:, None] - 0.5 * couple - 0.5 * prior[None, :]
    return np.where(x_ok[:, None] & k_ok[None, :], value, -np.inf)


class Demo(jm2d.Evaluator):
    def __init__(self, context: bytes):
        d = jm2d.decode_demo_context(context)
        self.x_dim, self.k_dim = d["x_dim"], d["k_dim"]
        self.target = float(d["target"])  # an f32, exactly
        self.lam = float(d["lambda_"])
        self.k_max = np.float32(d["k_max"])
        self.x_limit = float(d["x_limit"])

    def log_weights(self, xs, ks, out):
        out[...] = demo_log_weights(self, xs, ks)


class DemoReturn(Demo):
    def log_weights(self, xs, ks):
        return demo_log_weights(self, xs, ks)


class Faulty(DemoReturn):
    def log_weights(self, xs, ks):
        if self.target > 100:
            raise RuntimeError(f"boom from python: target {self.target} is out of range")
        return demo_log_weights(self, xs, ks)


KEPT = []


class KeepView(Demo):
    def log_weights(self, xs, ks, out):
        if self.target > 100:
            KEPT.append(xs[0])  # a view of shared memory kept past the call: not allowed
        out[...] = demo_log_weights(self, xs, ks)


MODES = {"out": Demo, "return": DemoReturn, "faulty": Faulty, "keep-view": KeepView}

if __name__ == "__main__":
    _, rest = jm2d.parse_worker_args()
    p = argparse.ArgumentParser()
    p.add_argument("--mode", choices=sorted(MODES), default="out")
    mode = p.parse_args(rest).mode
    MODES[mode].serve()
