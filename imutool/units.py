"""Unit conversion at the boundary: everything inside imutool is s, m/s², rad/s, µT, °C (DESIGN §2)."""

import math

from imutool.errors import ImutoolError

STANDARD_GRAVITY = 9.80665  # m/s², the ISO 80000 value used for "g" unit conversion

_FACTORS = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9},
    "acc": {"m/s^2": 1.0, "m/s2": 1.0, "m/s²": 1.0, "mps2": 1.0, "g": STANDARD_GRAVITY,
            "mg": STANDARD_GRAVITY * 1e-3},
    "gyr": {"rad/s": 1.0, "deg/s": math.pi / 180.0, "dps": math.pi / 180.0, "°/s": math.pi / 180.0,
            "mrad/s": 1e-3},
    "mag": {"uT": 1.0, "µT": 1.0, "ut": 1.0, "T": 1e6, "tesla": 1e6, "mT": 1e3, "nT": 1e-3,
            "gauss": 100.0, "G": 100.0, "mG": 0.1, "mgauss": 0.1,
            "counts": 1.0},   # raw sensor counts, kept as read: `calibrate mag` fits them and scales to µT
}

#: The unit each quantity is stored in inside imutool.
SI_UNITS = {"time": "s", "acc": "m/s^2", "gyr": "rad/s", "mag": "uT"}


def unit_names(kind: str) -> list[str]:
    """The unit spellings accepted for a quantity ("time", "acc", "gyr", "mag")."""
    return list(_FACTORS[kind])


def factor(kind: str, unit: str) -> float:
    """Multiplier that converts a value of ``kind`` given in ``unit`` to imutool's unit."""
    try:
        table = _FACTORS[kind]
    except KeyError:
        raise ImutoolError(f"unknown quantity {kind!r}") from None
    if unit in table:
        return table[unit]
    lowered = {name.lower(): value for name, value in table.items()}
    if unit.lower() in lowered and unit not in ("mg", "mG"):
        return lowered[unit.lower()]
    raise ImutoolError(f"unknown {kind} unit {unit!r} (choose from {', '.join(table)})")
