"""What every fusion algorithm declares: its parameters (defaults, ranges, docs) and a batch ``run``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from imutool.errors import ImutoolError


@dataclass(frozen=True)
class Param:
    """One tunable parameter: default value, inclusive range [low, high], and a one-line doc with units."""
    default: float | int | str
    doc: str
    low: float | None = None
    high: float | None = None
    choices: tuple = ()


@dataclass(frozen=True)
class Algorithm:
    """A fusion algorithm. ``run(recording, params) -> (N, 4)`` body→earth [w, x, y, z] in earth frame ``frame``.

    ``recording`` is already calibrated; without magnetometer (``recording.mag is None``) the algorithm runs 6D
    (or raises ImutoolError when it needs a magnetometer, ``needs_mag``). ``blocks(recording, params, out)``,
    when the algorithm has it, computes the same into ``out`` (N, 4) a block of samples at a time, yielding
    the number of rows done so far, so that writing the output can overlap the filtering. ``from_noise``, when
    the algorithm has it, maps a calibration's measured ``noise`` section to its parameters (``fuse -c``).
    """
    name: str
    doc: str
    run: Callable
    blocks: Callable | None = None
    frame: str = "ned"
    params: dict = field(default_factory=dict)
    needs_mag: bool = False
    from_noise: Callable | None = None
    #: parameters whose defaults were chosen with BROAD in view: the grid benchmarks/accuracy.py
    #: cross-validates them over (leave one trial out), so that the BROAD figure reported is not in-sample
    tuning_grid: dict | None = None

    def resolve(self, given: dict) -> dict:
        """Defaults overridden by ``given`` (strings from the CLI are converted), each checked against its range."""
        unknown = sorted(set(given) - set(self.params))
        if unknown:
            known = ", ".join(sorted(self.params)) or "none"
            raise ImutoolError(f"{self.name}: unknown parameter {unknown[0]!r} (parameters: {known})")
        values = {}
        for key, param in self.params.items():
            values[key] = _convert(self.name, key, param, given[key]) if key in given else param.default
        return values


def _convert(algorithm: str, key: str, param: Param, value):
    if param.choices:
        if str(value) not in param.choices:
            raise ImutoolError(f"{algorithm}: {key} must be one of {', '.join(param.choices)}, got {value!r}")
        return str(value)
    kind = type(param.default)
    try:
        number = kind(value) if kind is not bool else str(value).lower() in ("1", "true", "yes", "on")
    except (TypeError, ValueError):
        raise ImutoolError(f"{algorithm}: {key} must be a {kind.__name__}, got {value!r}") from None
    if kind in (int, float) and not (number == number):
        raise ImutoolError(f"{algorithm}: {key} must be a number, got {value!r}")
    if param.low is not None and number < param.low or param.high is not None and number > param.high:
        raise ImutoolError(f"{algorithm}: {key}={number} is outside [{param.low}, {param.high}]")
    return number
