"""Sensor error models: what a MEMS accelerometer, gyroscope and magnetometer make of the true motion.

accelerometer  raw = A @ f + b_a(t) + white noise            A = diag(scale) @ S, the rows of S the sensing
                                                             axes in the body frame (triangular: body x =
                                                             accelerometer x, body y in its x–y plane; or
                                                             the old symmetric shape); f specific force;
                                                             b_a(t) = offset + random walk
gyroscope      raw = G @ ω + b(t) + white noise              G = diag(gyro_scale) @ (sensing axes in the
                                                             body frame); b(t) = constant bias + random walk
                                                             (+ linear drift, gyro_drift)
magnetometer   raw = S @ m + hard_iron + noise (+ spikes)    S symmetric soft-iron distortion,
                                                             m the true field in the sensor frame:
                                                             R(q)ᵀ·B(position) + attached magnet
White noise of density N (unit/√Hz) sampled at f_s Hz has standard deviation N·√f_s per sample; a bias
random walk of density K (unit/s/√Hz = unit/√s) steps by K·√Δt per sample. These are the N and K an Allan
deviation reads (σ(τ) = N/√τ and K·√(τ/3)).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from imutool.errors import ImutoolError


@dataclass
class SensorErrors:
    """Sensor errors and the environment. Defaults: a typical consumer MEMS 9-axis IMU (MPU-9250 /
    ICM-20948 class) in a mid-latitude field. ``SensorErrors.ideal()`` is a perfect sensor (no clipping).
    Raw samples are clipped to ± the ranges (saturation)."""

    acc_offset: object = (0.15, -0.10, 0.25)        #: m/s², added to every sample
    acc_scale: object = (1.010, 0.985, 1.020)       #: sensitivity per axis (1 = perfect)
    #: angles (xy, xz, yz) of the sensing axes (see ``acc_misalignment_shape``); a scalar θ gives
    #: triangular (θ, −θ, θ): every pair of axes θ off orthogonal; symmetric (+θ/√2, −θ/√2, +θ/√2):
    #: every axis θ off its nominal direction
    acc_misalignment_deg: object = 0.5
    #: "triangular" (Tedaldi et al. 2014 / imu_tk): x = (1, 0, 0), y = (sin xy, cos xy, 0),
    #: z = (sin xz, sin yz, ·) in the body frame; "symmetric": A = √s_i √s_j (1, sin θ_ij off the diagonal)
    acc_misalignment_shape: str = "triangular"
    acc_noise_density: float = 2.5e-3               #: m/s²/√Hz (≈ 250 µg/√Hz)
    acc_bias_walk: float = 0.0                      #: m/s²/√s (= m/s³/√Hz), offset random walk
    gyro_bias: object = (0.008, -0.005, 0.012)      #: rad/s at t = 0 (≈ 0.46, −0.29, 0.69 °/s)
    gyro_bias_walk: float = 1e-5                    #: rad/s/√s, bias random walk
    gyro_noise_density: float = 1.75e-4             #: rad/s/√Hz (0.01 °/s/√Hz)
    gyro_scale: object = 1.0                        #: sensitivity per axis (1 = perfect)
    #: sin of these angles is how much gyro axis i senses body axis j, pairs (xy, xz, yx, yz, zx, zy);
    #: a scalar θ gives (+, −, +, −, +, −) θ/√2: every axis θ off its nominal direction
    gyro_misalignment_deg: object = 0.0
    mag_hard_iron: object = (12.0, -25.0, 8.0)      #: µT, added to every sample
    #: symmetric positive definite soft-iron distortion S: raw = S @ true + hard_iron
    mag_soft_iron: object = ((1.05, 0.03, -0.02), (0.03, 0.97, 0.04), (-0.02, 0.04, 1.01))
    mag_noise: float = 0.4                          #: µT, standard deviation per sample and axis
    mag_outliers: float = 0.0                       #: fraction of mag samples hit by a 20–60 µT spike
    #: magnetic disturbances: ((start s, end s, (north, east, down) µT added to the earth field), …)
    mag_disturbances: tuple = ()
    field_strength: float = 50.0                    #: µT
    field_inclination_deg: float = 60.0             #: dip, positive downwards (northern hemisphere)
    #: declination 0 puts magnetic north on the truth's north axis, so magnetic heading = true heading
    field_declination_deg: float = 0.0
    gravity: float = 9.80665                        #: m/s²
    acc_range: float = 16 * 9.80665                 #: m/s², raw samples clip at ±range (±16 g)
    gyro_range: float = np.radians(2000.0)          #: rad/s (±2000 °/s)
    mag_range: float = 4900.0                       #: µT (AK8963)
    # --- slow gyroscope drift and magnetic environments beyond the earth field (see docs/simulate.md)
    gyro_bias_drift: object = 0.0                   #: rad/s per s, the bias changes linearly with time
    #: µT in the sensor frame: a magnet attached to the device from ``mag_attached_at`` s on (0: none)
    mag_attached: object = 0.0
    mag_attached_at: float | None = None            #: s; None: half the recording's duration
    #: indoor field: the earth field turned by up to this angle (°), smoothly with position (0: none)
    mag_indoor_deg: float = 0.0
    mag_indoor_wavelength: float = 2.0              #: m, shortest wavelength of the indoor variation

    _RANGES = ("acc_range", "gyro_range", "mag_range")

    def __post_init__(self):
        for name in ("acc_offset", "acc_scale", "gyro_bias", "gyro_scale", "mag_hard_iron"):
            setattr(self, name, _vector(name, getattr(self, name)))
        if self.acc_misalignment_shape not in ("triangular", "symmetric"):
            raise ImutoolError(f"SensorErrors.acc_misalignment_shape: 'triangular' or 'symmetric', got "
                               f"{self.acc_misalignment_shape!r}")
        soft = np.asarray(self.mag_soft_iron, float)
        if soft.shape != (3, 3) or not np.all(np.isfinite(soft)):
            raise ImutoolError(f"SensorErrors.mag_soft_iron: expected a 3x3 matrix, got shape {soft.shape}")
        if not np.allclose(soft, soft.T, atol=1e-12) or np.linalg.eigvalsh(soft).min() <= 0:
            raise ImutoolError("SensorErrors.mag_soft_iron must be symmetric positive definite")
        self.mag_soft_iron = soft
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in self._RANGES:
                if not value > 0:
                    raise ImutoolError(f"SensorErrors.{f.name} must be > 0 (inf: no clipping), got {value!r}")
            elif isinstance(value, (int, float)) and not np.isfinite(value):
                raise ImutoolError(f"SensorErrors.{f.name}: not finite ({value!r})")
        for name in ("acc_noise_density", "acc_bias_walk", "gyro_bias_walk", "gyro_noise_density", "mag_noise"):
            if getattr(self, name) < 0:
                raise ImutoolError(f"SensorErrors.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.mag_outliers <= 1:
            raise ImutoolError(f"SensorErrors.mag_outliers is a fraction in [0, 1], got {self.mag_outliers!r}")
        if self.field_strength <= 0 or self.gravity <= 0:
            raise ImutoolError("SensorErrors: field_strength and gravity must be positive")
        self.mag_disturbances = tuple(_disturbance(d) for d in self.mag_disturbances)
        _check_environment(self)
        for name, matrix in (("accelerometer", self.acc_matrix), ("gyroscope", self.gyro_matrix)):
            if not np.linalg.det(matrix) > 0:
                raise ImutoolError(f"SensorErrors: {name} scale/misalignment is singular or mirrors the axes")

    @classmethod
    def ideal(cls, **changes) -> "SensorErrors":
        """A perfect sensor (no offsets, scale 1, no noise or outliers), same field and gravity;
        ``changes`` set individual fields, e.g. ``SensorErrors.ideal(mag_noise=0.5)``."""
        perfect = cls(acc_offset=0.0, acc_scale=1.0, acc_misalignment_deg=0.0, acc_noise_density=0.0,
                      gyro_bias=0.0, gyro_bias_walk=0.0, gyro_noise_density=0.0, mag_hard_iron=0.0,
                      mag_soft_iron=np.eye(3), mag_noise=0.0, mag_outliers=0.0, acc_range=np.inf,
                      gyro_range=np.inf, mag_range=np.inf)
        return replace(perfect, **changes)

    def with_preset(self, name: str, seed: int = 0) -> "SensorErrors":
        """These errors with preset ``name`` (see :func:`preset_changes`) drawn from ``seed``."""
        rng = np.random.default_rng([int(seed), 10 + (PRESETS.index(name) if name in PRESETS else 0)])
        return replace(self, **preset_changes(name, rng))

    @property
    def acc_matrix(self) -> np.ndarray:
        """The accelerometer's sensitivity matrix A (raw = A f + offset): lower triangular in the
        triangular shape (row i = scale_i × sensing axis i in the body frame), else symmetric."""
        triangular = self.acc_misalignment_shape == "triangular"
        pattern = np.array([1.0, -1.0, 1.0]) * (1.0 if triangular else 1 / np.sqrt(2))
        angles = _angles("acc_misalignment_deg", self.acc_misalignment_deg, pattern, "three (xy, xz, yz)")
        xy, xz, yz = np.sin(np.radians(angles))
        if triangular:
            axes = np.array([[1.0, 0, 0], [xy, np.sqrt(1 - xy * xy), 0], [xz, yz, np.sqrt(1 - xz * xz - yz * yz)]])
            return self.acc_scale[:, None] * axes
        s = np.sqrt(self.acc_scale)
        shape = np.array([[1.0, xy, xz], [xy, 1.0, yz], [xz, yz, 1.0]])
        return s[:, None] * shape * s[None, :]

    @property
    def gyro_matrix(self) -> np.ndarray:
        """The gyroscope's sensitivity matrix G (raw = G ω + bias): row i = scale_i × unit sensing axis i."""
        angles = _angles("gyro_misalignment_deg", self.gyro_misalignment_deg,
                         np.array([1.0, -1, 1, -1, 1, -1]) / np.sqrt(2), "six (xy, xz, yx, yz, zx, zy)")
        xy, xz, yx, yz, zx, zy = np.sin(np.radians(angles))
        axes = np.array([[1.0, xy, xz], [yx, 1.0, yz], [zx, zy, 1.0]])
        return self.gyro_scale[:, None] * axes / np.linalg.norm(axes, axis=1, keepdims=True)

    def field_ned(self) -> np.ndarray:
        """The earth's magnetic field in NED, µT."""
        inc, dec = np.radians(self.field_inclination_deg), np.radians(self.field_declination_deg)
        return self.field_strength * np.array([np.cos(inc) * np.cos(dec), np.cos(inc) * np.sin(dec), np.sin(inc)])


def _vector(name, value) -> np.ndarray:
    try:
        array = np.broadcast_to(np.asarray(value, float), (3,)).copy()
    except ValueError:
        raise ImutoolError(f"SensorErrors.{name}: expected one number or three, got {value!r}") from None
    if not np.all(np.isfinite(array)):
        raise ImutoolError(f"SensorErrors.{name}: not finite ({value!r})")
    return array


def _angles(name, value, pattern, count) -> np.ndarray:
    """Misalignment angles (degrees): one angle θ → θ·``pattern``, or exactly len(pattern) angles."""
    angles = np.atleast_1d(np.asarray(value, float))
    if angles.shape == (1,):
        angles = angles[0] * pattern
    if angles.shape != pattern.shape or not np.all(np.isfinite(angles)):
        raise ImutoolError(f"SensorErrors.{name}: expected one angle or {count}, got {value!r}")
    return angles


def _disturbance(item):
    try:
        start, end, vector = item
        vector = np.broadcast_to(np.asarray(vector, float), (3,)).copy()
        start, end = float(start), float(end)
    except (TypeError, ValueError):
        raise ImutoolError(f"SensorErrors.mag_disturbances: expected (start, end, (north, east, down)), "
                           f"got {item!r}") from None
    if not end > start:
        raise ImutoolError(f"SensorErrors.mag_disturbances: end must be after start in {item!r}")
    return start, end, vector


def _check_environment(errors):
    for name in ("gyro_bias_drift", "mag_attached"):
        setattr(errors, name, _vector(name, getattr(errors, name)))
    at = errors.mag_attached_at
    if at is not None and not (isinstance(at, (int, float)) and np.isfinite(at) and at >= 0):
        raise ImutoolError(f"SensorErrors.mag_attached_at must be >= 0 s (or None: mid-recording), got {at!r}")
    if not 0 <= errors.mag_indoor_deg <= 90:
        raise ImutoolError(f"SensorErrors.mag_indoor_deg must be in [0, 90]°, got {errors.mag_indoor_deg!r}")
    if not errors.mag_indoor_wavelength > 0:
        raise ImutoolError(f"SensorErrors.mag_indoor_wavelength must be > 0 m, got {errors.mag_indoor_wavelength!r}")


#: named sets of errors drawn from a seed (SensorErrors.with_preset)
PRESETS = ("uncalibrated-mag", "gyro-drift", "attached", "indoor")


def preset_changes(name: str, rng) -> dict:
    """SensorErrors fields of preset ``name`` with values drawn from ``rng``:

    - ``uncalibrated-mag``: hard iron 20–80 µT in a random direction, soft iron with principal gains
      1 ± up to 15 % about random axes (symmetric positive definite);
    - ``gyro-drift``: bias 0.5–2 °/s in a random direction that changes by 0.3–1 °/s per minute
      (linear drift, random direction) plus a random walk of 1e-4 rad/s/√s;
    - ``attached``: a magnet of 20–60 µT (random direction, sensor frame) attached mid-recording;
    - ``indoor``: the field's direction turned by up to 5–20° as the device moves (wavelengths as set).
    """
    from scipy.spatial.transform import Rotation

    def direction():
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    if name == "uncalibrated-mag":
        axes = Rotation.from_quat(rng.normal(size=4)).as_matrix()
        soft = axes @ np.diag(1 + rng.uniform(-0.15, 0.15, size=3)) @ axes.T
        return {"mag_hard_iron": direction() * rng.uniform(20, 80), "mag_soft_iron": (soft + soft.T) / 2}
    if name == "gyro-drift":
        return {"gyro_bias": direction() * np.radians(rng.uniform(0.5, 2.0)),
                "gyro_bias_drift": direction() * np.radians(rng.uniform(0.3, 1.0)) / 60, "gyro_bias_walk": 1e-4}
    if name == "attached":
        return {"mag_attached": direction() * rng.uniform(20, 60)}
    if name == "indoor":
        return {"mag_indoor_deg": rng.uniform(5, 20)}
    raise ImutoolError(f"simulate: unknown preset {name!r} (choose from {', '.join(PRESETS)})")


def gyro_drift(time, errors: SensorErrors) -> np.ndarray:
    """(N,3) rad/s: the slow linear change of the gyroscope bias since t = 0."""
    return np.asarray(time, float)[:, None] * errors.gyro_bias_drift


def attached_field(time, errors: SensorErrors, duration) -> np.ndarray:
    """(M,3) µT sensor frame: the attached magnet's field, present from ``mag_attached_at`` (None: duration/2)."""
    at = duration / 2 if errors.mag_attached_at is None else errors.mag_attached_at
    return (np.asarray(time, float) >= at)[:, None] * errors.mag_attached


def indoor_field(position, errors: SensorErrors, rng) -> np.ndarray:
    """(M,3) µT in NED: the earth field turned by the rotation vector r(p) at each position p (m, NED).

    r(p) = θ/√3 · Σ_i e_i sin(k_i·p + φ_i): three plane waves along random orthonormal axes e_i, wave
    vectors k_i of random direction and wavelength λ…2λ (λ = ``mag_indoor_wavelength``), so |r| ≤ θ
    (``mag_indoor_deg``), the strength stays the earth's and both direction and dip vary smoothly.
    """
    from scipy.spatial.transform import Rotation

    earth = errors.field_ned()
    if errors.mag_indoor_deg == 0:
        return np.broadcast_to(earth, (len(position), 3)).copy()
    axes = Rotation.from_quat(rng.normal(size=4)).as_matrix()
    waves = rng.normal(size=(3, 3))
    waves *= 2 * np.pi / (np.linalg.norm(waves, axis=1, keepdims=True) * errors.mag_indoor_wavelength
                          * rng.uniform(1, 2, size=(3, 1)))
    phase = rng.uniform(0, 2 * np.pi, size=3)
    rotvec = np.sin(np.asarray(position, float) @ waves.T + phase) @ axes.T
    return Rotation.from_rotvec(rotvec * np.radians(errors.mag_indoor_deg) / np.sqrt(3)).apply(earth)


def white(rng, shape, sigma) -> np.ndarray:
    return rng.normal(0.0, sigma, size=shape) if sigma > 0 else np.zeros(shape)


def accelerometer(specific_force, errors: SensorErrors, rate, rng) -> np.ndarray:
    """Raw accelerometer samples (m/s²) from the true specific force in the sensor frame."""
    noise = white(rng, specific_force.shape, errors.acc_noise_density * np.sqrt(rate))
    raw = specific_force @ errors.acc_matrix.T + errors.acc_offset + noise
    if errors.acc_bias_walk > 0:     # drawn after the noise: without a walk the output is unchanged
        raw += np.cumsum(white(rng, raw.shape, errors.acc_bias_walk / np.sqrt(rate)), axis=0)
    return np.clip(raw, -errors.acc_range, errors.acc_range)


def gyroscope(omega, time, errors: SensorErrors, rate, rng):
    """(raw gyroscope samples, true bias at each sample), rad/s."""
    steps = np.sqrt(np.diff(time, prepend=time[:1]))[:, None]
    walk = np.cumsum(white(rng, omega.shape, errors.gyro_bias_walk) * steps, axis=0)
    bias = errors.gyro_bias + walk
    sensed = omega if np.array_equal(errors.gyro_matrix, np.eye(3)) else omega @ errors.gyro_matrix.T
    raw = sensed + bias + white(rng, omega.shape, errors.gyro_noise_density * np.sqrt(rate))
    return np.clip(raw, -errors.gyro_range, errors.gyro_range), bias


def disturbance(time, errors: SensorErrors):
    """(field added in NED (M,3) µT, mask of disturbed samples) from ``errors.mag_disturbances``."""
    added = np.zeros((len(time), 3))
    mask = np.zeros(len(time), dtype=bool)
    for start, end, vector in errors.mag_disturbances:
        inside = (time >= start) & (time < end)
        added[inside] += vector
        mask |= inside
    return added, mask


def magnetometer(field_sensor, errors: SensorErrors, rng):
    """(raw magnetometer samples µT, mask of samples with an outlier spike) from the true sensor-frame field."""
    raw = field_sensor @ errors.mag_soft_iron.T + errors.mag_hard_iron
    raw += white(rng, raw.shape, errors.mag_noise)
    outlier = np.zeros(len(raw), dtype=bool)
    count = int(round(errors.mag_outliers * len(raw)))
    if count:
        hit = rng.choice(len(raw), size=count, replace=False)
        direction = rng.normal(size=(count, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        raw[hit] += direction * rng.uniform(20.0, 60.0, size=(count, 1))
        outlier[hit] = True
    return np.clip(raw, -errors.mag_range, errors.mag_range), outlier
