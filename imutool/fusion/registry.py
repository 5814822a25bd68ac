"""Name → Algorithm. Each module named in MODULES exposes ``ALGORITHM``; a module missing from the checkout
(or failing to import for lack of an optional dependency) is skipped."""

from __future__ import annotations

import importlib
from functools import lru_cache

from imutool.errors import ImutoolError

MODULES = ("madgwick", "mahony", "ekf", "mekf", "vqf", "ecompass")

#: The rule for the default (issue 9): the algorithm whose *worst* ratio of mean total error against the vqf
#: package, over every data set of the evaluation, is lowest; while no own algorithm is ≤ 1.00 on every set,
#: the default is the vqf package itself. WORST_RATIO holds each own causal algorithm's worst ratio, as
#: measured (default parameters; docs/fusion.md has the table and the commands); re-measure and update it
#: when an algorithm changes.
WORST_RATIO = {"mekf": 0.97, "ekf": 1.67}   # simulated sets: 40 seeds (101–140) since 2026-12-16
REFERENCE = "vqf"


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
    """Name of the default algorithm by the rule of ``WORST_RATIO``: an own algorithm that is never worse than
    the vqf package (the lowest worst ratio), else vqf; without the vqf package, the lowest worst ratio."""
    table = algorithms()
    measured = sorted((ratio, name) for name, ratio in WORST_RATIO.items() if name in table)
    if measured and (measured[0][0] <= 1.0 or REFERENCE not in table):
        return measured[0][1]
    return REFERENCE if REFERENCE in table else next(iter(table))


def why_default() -> str:
    """One line saying why ``default()`` is the default."""
    name = default()
    if name == REFERENCE:
        best = min(WORST_RATIO, key=WORST_RATIO.get)
        return (f"{name}: no own filter is within 1.00× of the vqf package on every evaluation set "
                f"(best worst ratio: {best} {WORST_RATIO[best]:.2f}×; docs/fusion.md)")
    return f"{name}: never worse than the vqf package (worst ratio {WORST_RATIO[name]:.2f}×; docs/fusion.md)"


def get(name: str | None = None):
    """The Algorithm called ``name`` (None → the default); an unknown name is an ImutoolError."""
    table = algorithms()
    name = name or default()
    try:
        return table[name.lower()]
    except KeyError:
        raise ImutoolError(f"unknown algorithm {name!r} (choose from {', '.join(table)})") from None
