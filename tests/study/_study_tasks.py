"""Cheap task functions for the runner's tests (importable by worker processes and Ray)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np


def noisy_mean(settings, inputs):
    """A seeded Monte-Carlo estimate: the result depends on the settings' seed alone."""
    rng = np.random.default_rng(settings["seed"])
    x = rng.normal(settings["mu"], 1.0, size=200)
    return {"mean": float(x.mean()), "first": float(x[0]),
            "inputs": sorted(inputs), "from_deps": sum(v["mean"] for v in inputs.values())}


def maybe_fail(settings, inputs):
    """Raises, kills its own process, or returns, as ``settings["action"]`` says."""
    action = settings["action"]
    if action == "raise":
        raise ValueError(f"task {settings['i']} raises on purpose")
    if action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if action == "kill-once":  # kills the process unless a marker file says not to
        marker = Path(settings["marker"])
        if not marker.exists():
            os.kill(os.getpid(), signal.SIGKILL)
    if "log" in settings:  # which tasks ran in which process
        with open(settings["log"], "a") as f:
            f.write(f"{settings['i']} {os.getpid()}\n")
    return {"i": settings["i"], "square": settings["i"] ** 2}
