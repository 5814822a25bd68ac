"""Name → Algorithm. Each module named in MODULES exposes ``ALGORITHM``; a module missing from the checkout
(or failing to import for lack of an optional dependency) is skipped."""

from __future__ import annotations

import importlib
from functools import lru_cache

from imutool.errors import ImutoolError

MODULES = ("madgwick", "mahony", "ekf", "vqf", "ecompass")
#: causal algorithms by mean total error on the 16 shared BROAD trials, best first (default parameters;
#: benchmarks/broad_accuracy.py, docs/fusion.md). The default is the first one present in this checkout.
BY_ACCURACY = ("ekf", "vqf", "madgwick", "mahony", "ecompass")


@lru_cache(maxsize=None)
def algorithms() -> dict:
    """{name: Algorithm} of every algorithm available in this installation, in MODULES order."""
    found = {}
    for name in MODULES:
        try:
            module = importlib.import_module(f"imutool.fusion.{name}")
        except ModuleNotFoundError as exc:
            if exc.name not in (f"imutool.fusion.{name}", "vqf"):
                raise
            continue
        algorithm = getattr(module, "ALGORITHM", None)
        if algorithm is not None:
            found[algorithm.name] = algorithm
    return found


def default() -> str:
    """Name of the default algorithm: the most accurate on BROAD among those available."""
    table = algorithms()
    return next((name for name in BY_ACCURACY if name in table), next(iter(table)))


def get(name: str | None = None):
    """The Algorithm called ``name`` (None → the default); an unknown name is an ImutoolError."""
    table = algorithms()
    name = name or default()
    try:
        return table[name.lower()]
    except KeyError:
        raise ImutoolError(f"unknown algorithm {name!r} (choose from {', '.join(table)})") from None
