"""Coverage of the unit sphere by measured directions, in equal-area cells.

The sphere is cut into ``BANDS`` bands of equal height in z (Archimedes: equal height = equal area) and
each band into ``SECTORS`` equal sectors of azimuth, so every cell has area 4π / (BANDS·SECTORS).
"""

from __future__ import annotations

import numpy as np

BANDS = 6
SECTORS = 12
CELLS = BANDS * SECTORS

#: (name, axis index, sign) of the six half-spheres a person can be told to fill.
HALVES = (("+X", 0, 1), ("-X", 0, -1), ("+Y", 1, 1), ("-Y", 1, -1), ("+Z", 2, 1), ("-Z", 2, -1))


def cell_index(directions: np.ndarray) -> np.ndarray:
    """Cell number (0…CELLS-1) of each unit vector in ``directions`` (N, 3)."""
    d = np.asarray(directions, float)
    z = np.clip(d[:, 2], -1.0, 1.0)
    band = np.minimum(((z + 1.0) / 2.0 * BANDS).astype(int), BANDS - 1)
    azimuth = np.arctan2(d[:, 1], d[:, 0]) % (2 * np.pi)
    sector = np.minimum((azimuth / (2 * np.pi) * SECTORS).astype(int), SECTORS - 1)
    return band * SECTORS + sector


def cell_centres() -> np.ndarray:
    """(CELLS, 3) unit vectors at the centre of each cell."""
    band, sector = np.divmod(np.arange(CELLS), SECTORS)
    z = -1.0 + (band + 0.5) * 2.0 / BANDS
    azimuth = (sector + 0.5) * 2 * np.pi / SECTORS
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack([rho * np.cos(azimuth), rho * np.sin(azimuth), z])


def cell_counts(directions: np.ndarray) -> np.ndarray:
    """Number of directions falling in each cell (CELLS,)."""
    return np.bincount(cell_index(directions), minlength=CELLS)


def coverage(directions: np.ndarray, min_count: int = 1) -> dict:
    """Coverage summary: ``percent`` of cells with ≥ ``min_count`` samples and per-half ``halves`` percent."""
    filled = cell_counts(directions) >= min_count
    centres = cell_centres()
    halves = {}
    for name, axis, sign in HALVES:
        inside = sign * centres[:, axis] > 0
        halves[name] = float(100.0 * filled[inside].mean())
    return {"percent": float(100.0 * filled.mean()), "halves": halves}


def advice(halves: dict, threshold: float = 25.0) -> str | None:
    """What to do for the emptiest half-sphere below ``threshold`` percent, or None when all are filled."""
    name, percent = min(halves.items(), key=lambda item: item[1])
    if percent >= threshold:
        return None
    others = {"X": "Y or Z", "Y": "X or Z", "Z": "X or Y"}[name[1]]
    state = "empty" if percent == 0 else f"only {percent:.0f} % covered"
    return f"the {name} half is {state}: rotate about {others} so the {name} side faces the field"
