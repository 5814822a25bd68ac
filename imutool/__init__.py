"""imutool — IMU recording, calibration and sensor fusion.

Public API (imported lazily so that ``imutool --help`` stays instant)::

    import imutool
    rec = imutool.load("run.mcap")              # Recording: time, acc, gyr, mag_time, mag (SI units)
    imutool.save(rec, "run.csv")
    ori = imutool.fuse(rec, algorithm="vqf")    # Orientation: time, quat [w, x, y, z], euler_deg()
"""

__version__ = "0.1.0"

_EXPORTS = {
    "Recording": ("imutool.recording", "Recording"),
    "Orientation": ("imutool.orientation", "Orientation"),
    "ImutoolError": ("imutool.errors", "ImutoolError"),
    "load": ("imutool.formats", "load"),
    "save": ("imutool.formats", "save"),
    "ReadOptions": ("imutool.formats", "ReadOptions"),
    "load_orientation": ("imutool.formats", "load_orientation"),
    "save_orientation": ("imutool.formats", "save_orientation"),
    "Calibration": ("imutool.calibration.model", "Calibration"),
    "load_calibration": ("imutool.calibration.model", "load_calibration"),
    "fuse": ("imutool.fusion", "fuse"),
    "simulate": ("imutool.simulate", "simulate"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'imutool' has no attribute {name!r}")
    import importlib
    module, attr = _EXPORTS[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__():
    return __all__
