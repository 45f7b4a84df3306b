"""A custom constraint written in Python, served as the JM2D service's potential evaluator:
the plan x ∈ R^2 (a waypoint from the two-mode planner) and the model-based variable k ∈ R^2
(the model-based module's own waypoint) must both stay out of a keep-out disc, and k is pulled
towards x:

    ℓ(x, k) = -‖k - x‖² / (2λ) - ‖k‖² / 2     if ‖x - c‖ ≥ r and ‖k - c‖ ≥ r,   -inf otherwise.

The disc (centre c, radius r) and λ come with every request, in the scenario context (a JSON body
in the JM2C envelope, version 1): the controller decides, the sampler never looks inside.

The supervisor starts it from service.toml:  [evaluator] command = ["python3", "keep_out_disc.py"]
"""

import json

import numpy as np

import jm2d

CONTEXT_VERSION = 1


def keep_out_context(center, radius, lam=0.05) -> bytes:
    """The context a controller sends (see controller.py)."""
    body = json.dumps({"center": list(center), "radius": radius, "lambda": lam}).encode()
    return jm2d.encode_context(CONTEXT_VERSION, body)


class KeepOutDisc(jm2d.Evaluator):
    x_dim = 2
    k_dim = 2

    def __init__(self, context: bytes):
        c = json.loads(jm2d.decode_context(CONTEXT_VERSION, context))
        self.center = np.asarray(c["center"], dtype=np.float64)
        self.radius = float(c["radius"])
        self.lam = float(c["lambda"])
        if self.center.shape != (2,) or not self.radius >= 0 or not self.lam > 0:
            raise ValueError("context: `center` must have 2 values, `radius` >= 0, `lambda` > 0")

    def log_weights(self, xs, ks, out):
        # xs (nx, 2) and ks (nk, 2): float32 views of shared memory; out (nx, nk) float64.
        x = xs.astype(np.float64)
        k = ks.astype(np.float64)
        x_ok = np.linalg.norm(x - self.center, axis=1) >= self.radius
        k_ok = np.linalg.norm(k - self.center, axis=1) >= self.radius
        pull = ((k[None, :, :] - x[:, None, :]) ** 2).sum(axis=2) / (2 * self.lam)
        prior = 0.5 * (k**2).sum(axis=1)
        out[...] = np.where(x_ok[:, None] & k_ok[None, :], -pull - prior[None, :], -np.inf)


if __name__ == "__main__":
    KeepOutDisc.serve()
