"""Helpers for tests, benchmarks and examples that start a real service from Python: where the
workspace's binaries are, the two-mode GMM test model, and service configurations."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Optional, Sequence

# The exact GMM "model" of the Rust tests (`jm2d_tests::test_model`): two modes in R^2.
GMM_TWO_MODES = """\
train_steps = 100

[schedule]
kind = "cosine"

[[components]]
weight = 0.6
mean = [0.5, -0.4]
std = 0.15

[[components]]
weight = 0.4
mean = [-0.5, 0.3]
std = 0.1
"""


def _workspace_roots() -> list:
    roots = []
    for start in (Path.cwd(), Path(__file__).resolve().parent):
        for d in (start, *start.parents):
            cargo = d / "Cargo.toml"
            if cargo.is_file() and "[workspace]" in cargo.read_text(errors="replace"):
                roots.append(d)
                break
    return roots


def bin_dir() -> Path:
    """Where the workspace's release binaries are: ``$JM2D_BIN_DIR``, else
    ``$CARGO_TARGET_DIR/release``, else ``target/release`` of the enclosing cargo workspace."""
    if os.environ.get("JM2D_BIN_DIR"):
        return Path(os.environ["JM2D_BIN_DIR"])
    if os.environ.get("CARGO_TARGET_DIR"):
        return Path(os.environ["CARGO_TARGET_DIR"]) / "release"
    for root in _workspace_roots():
        d = root / "target" / "release"
        if d.is_dir():
            return d
    raise FileNotFoundError(
        "no target/release found: set JM2D_BIN_DIR to the directory of jm2d-service "
        "(build it with `cargo build --release --workspace --bins`)"
    )


def binary(name: str) -> str:
    """The path of a workspace binary (``jm2d-service``: ``$JM2D_SERVICE_BIN`` first)."""
    if name == "jm2d-service" and os.environ.get("JM2D_SERVICE_BIN"):
        return os.environ["JM2D_SERVICE_BIN"]
    p = bin_dir() / name
    if not p.is_file():
        raise FileNotFoundError(f"{p} does not exist: `cargo build --release --workspace --bins`")
    return str(p)


def write_model(name: str, text: str = GMM_TWO_MODES) -> str:
    """Writes a GMM model file (TOML) for service ``name`` and returns its path."""
    path = Path(tempfile.gettempdir()) / f"jm2d-py-model-{name}.toml"
    path.write_text(text)
    return str(path)


def unique_name(test: str) -> str:
    """A service name unique to this process and test (tests may run side by side)."""
    return f"py{os.getpid()}-{test}"[:64]


def python_evaluator(script: str, *args: str) -> list:
    """The ``[evaluator] command`` of a Python evaluator script run by this interpreter."""
    return [sys.executable, str(script), *args]


def service_config(
    name: str,
    evaluator: Sequence[str],
    *,
    denoisers: int = 1,
    evaluators: int = 1,
    model: Optional[str] = None,
    **extra,
) -> dict:
    """A service config (dict of service.toml keys) serving the GMM model with ``evaluator``
    (a command line; ``["{exe}", "demo-evaluator"]`` is the Rust demo evaluator)."""
    model = model or write_model(name)
    cfg = {
        "service_name": name,
        "denoiser": {
            "workers": denoisers,
            "command": ["{exe}", "denoiser-worker", "--model", model],
        },
        "evaluator": {"workers": evaluators, "command": list(evaluator)},
    }
    cfg.update(extra)
    return cfg


RUST_DEMO_EVALUATOR = ["{exe}", "demo-evaluator"]
