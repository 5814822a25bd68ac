"""Scenario trajectories: orientation (body→NED), body angular velocity and earth-frame linear acceleration.

Every trajectory is built from the closed-form signals of :mod:`imutool.simulate.signals`, so the
angular velocity is the exact derivative of the orientation and the acceleration the exact second
derivative of the position. The device's own axes are the sensor axes; "flat" means lying on a
table with its z axis up (the accelerometer reads +g on z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.simulate import signals as sg

UP_NED = np.array([0.0, 0.0, -1.0])
#: flat on a table, z up, x north (NED): 180° about x
FLAT = np.array([0.0, 1.0, 0.0, 0.0])
FACES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
Z = (0.0, 0.0, 1.0)


@dataclass
class Pose:
    """A still period: ``start``..``end`` s, the ``face`` that points up ("+x"… or "tilt"), ``up`` the true
    earth-up direction in the sensor frame (unit), ``quat`` the true body→NED orientation."""
    start: float
    end: float
    face: str
    up: np.ndarray
    quat: np.ndarray


@dataclass
class Trajectory:
    """``orientation`` factor (body→NED), ``acceleration(t)`` (N,3) m/s² in NED, still intervals, poses,
    ``position(t)`` (N,3) m in NED (None: the device stays at the origin); acceleration is its 2nd derivative."""
    orientation: sg.Factor
    acceleration: object
    duration: float
    still: list = field(default_factory=list)
    poses: list = field(default_factory=list)
    position: object = None

    def evaluate(self, t):
        """(quat (N,4) body→NED, omega (N,3) rad/s body frame, acc (N,3) m/s² NED linear acceleration)."""
        t = np.asarray(t, float)
        quat, omega = self.orientation.evaluate(t)
        return quat, omega, self.acceleration(t)

    def positions(self, t) -> np.ndarray:
        """(N,3) m in NED at the times ``t`` (s)."""
        t = np.asarray(t, float)
        return np.zeros((len(t), 3)) if self.position is None else self.position(t)

    def still_mask(self, t) -> np.ndarray:
        """True where the device is exactly still (no rotation, no acceleration)."""
        t = np.asarray(t, float)
        mask = np.zeros(len(t), dtype=bool)
        for start, end in self.still:
            mask |= (t >= start) & (t <= end)
        return mask


def _from_position(position: sg.Signal):
    return lambda t: position.evaluate(t)[2]


def _position_of(position: sg.Signal):
    return lambda t: position.evaluate(t)[0]


def _no_acceleration(t):
    return np.zeros((len(t), 3))


def _yaw(angle_rad) -> np.ndarray:
    return sg.quat_exp(np.array(Z) * angle_rad)


def _options(name, options, allowed):
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        known = ", ".join(sorted(allowed)) or "none"
        raise ImutoolError(f"simulate {name}: unknown option {unknown[0]!r} (options: {known})")
    return {key: options.get(key, default) for key, default in allowed.items()}


# ------------------------------------------------------------------ static


def static(rng, duration, **options):
    """Lying still: ``face`` up (default "+z", flat) with heading ``heading_deg`` (default 0 = x north)."""
    opts = _options("static", options, {"face": "+z", "heading_deg": 0.0})
    quat = _pose_quat(_face_vector(opts["face"]), np.radians(float(opts["heading_deg"])))
    pose = Pose(0.0, duration, opts["face"], _up_in_sensor(quat), quat)
    return Trajectory(sg.Fixed(quat), _no_acceleration, duration, [(0.0, duration)], [pose])


def _face_vector(face: str) -> np.ndarray:
    if face not in FACES:
        raise ImutoolError(f"simulate: unknown face {face!r} (choose from {', '.join(FACES)})")
    return np.array(FACES[face], float)


def _align(u, v) -> np.ndarray:
    """The shortest rotation taking unit vector ``u`` onto unit vector ``v``, as [w, x, y, z]."""
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(np.dot(u, v))
    if s < 1e-12:
        if c > 0:
            return np.array([1.0, 0, 0, 0])
        other = np.eye(3)[np.argmin(np.abs(u))]
        axis = np.cross(u, other)
        return sg.quat_exp(np.pi * axis / np.linalg.norm(axis))
    return sg.quat_exp(axis / s * np.arctan2(s, c))


def _pose_quat(up_sensor, heading, tilt_axis=None, tilt=0.0) -> np.ndarray:
    """Body→NED orientation with sensor vector ``up_sensor`` pointing up, turned by ``heading`` about the
    vertical, then tilted by ``tilt`` rad about the horizontal earth axis ``tilt_axis``."""
    quat = rotations.multiply(_yaw(heading), _align(np.asarray(up_sensor, float) / np.linalg.norm(up_sensor),
                                                     UP_NED))
    if tilt:
        quat = rotations.multiply(sg.quat_exp(np.asarray(tilt_axis) * tilt), quat)
    return rotations.normalize(quat)


def _up_in_sensor(quat) -> np.ndarray:
    return rotations.to_scipy(quat).apply(UP_NED, inverse=True)


# ------------------------------------------------------------------ six-pose / multi-pose


def _pose_directions(count, rng):
    """Labels and sensor-frame up vectors: the six faces, then the 12 edges, the 8 corners, then random."""
    faces = [(label, np.array(v, float)) for label, v in FACES.items()]
    if count < 6:
        raise ImutoolError(f"simulate six-pose: poses must be at least 6, got {count}")
    edges = [v for v in _signed_permutations([1, 1, 0])]
    corners = [v for v in _signed_permutations([1, 1, 1])]
    extras = [edges[i] for i in rng.permutation(len(edges))] + [corners[i] for i in rng.permutation(len(corners))]
    while len(extras) < count - 6:
        v = rng.normal(size=3)
        extras.append(v)
    extras = [("tilt", v / np.linalg.norm(v)) for v in extras[:count - 6]]
    chosen = faces + extras
    return [chosen[i] for i in rng.permutation(len(chosen))]


def _signed_permutations(base):
    found = set()
    for perm in ({(base[i], base[j], base[k]) for i, j, k in
                  [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]}):
        for signs in np.ndindex(2, 2, 2):
            v = tuple(p * (1 - 2 * s) for p, s in zip(perm, signs))
            found.add(v)
    return [np.array(v, float) for v in sorted(found)]


def six_pose(rng, duration, **options):
    """Still poses (default the six faces in random order, 3–5 s each) with hand motion between them.

    Options: ``poses`` (≥ 6; beyond six: tilted extras, edges then corners then random), ``pose_error_deg``
    (each pose tilted exactly that many degrees off its face, about a random horizontal axis),
    ``hold`` (mean still time per pose, s; default 4, or from ``duration``).
    """
    opts = _options("six-pose", options, {"poses": 6, "pose_error_deg": 0.0, "hold": None})
    count = int(opts["poses"])
    directions = _pose_directions(count, rng)
    error = np.radians(float(opts["pose_error_deg"]))
    quats = []
    for _, up in directions:
        beta = rng.uniform(0, 2 * np.pi)
        quats.append(_pose_quat(up, rng.uniform(-np.pi, np.pi), (np.cos(beta), np.sin(beta), 0.0), error))
    quats = np.array(quats)
    angles = [2 * np.arccos(min(1.0, abs(float(np.dot(a, b))))) for a, b in zip(quats[:-1], quats[1:])]
    moves = np.array([rng.uniform(1.5, 2.2) + 0.4 * angle for angle in angles])
    holds = rng.uniform(3.0, 5.0, size=count)
    if opts["hold"] is not None:
        holds *= float(opts["hold"]) / 4.0
    if duration is None:
        duration = float(holds.sum() + moves.sum())
    else:
        shortest = float(moves.sum() + holds.sum() / holds.min())   # every hold ≥ 1 s
        if duration < shortest:
            raise ImutoolError(f"simulate six-pose: duration {duration:g} s is too short for {count} poses "
                               f"(needs at least {np.ceil(shortest):.0f} s)")
        holds *= (duration - moves.sum()) / holds.sum()
    edges = np.cumsum(np.ravel(np.column_stack([holds, np.append(moves, 0.0)]))[:-1])
    hold_windows = [(0.0, edges[0])] + [(edges[2 * i - 1], edges[2 * i]) for i in range(1, count)]
    hold_windows[-1] = (hold_windows[-1][0], duration)
    move_windows = [(edges[2 * i], edges[2 * i + 1]) for i in range(count - 1)]
    orientation = sg.Compose(sg.Keyframes(quats, move_windows), _hand_wobble(rng, move_windows))
    position = _hand_translation(rng, move_windows)
    poses = [Pose(start, end, label, _up_in_sensor(q), q)
             for (start, end), (label, _), q in zip(hold_windows, directions, quats)]
    return Trajectory(orientation, _from_position(position), duration, hold_windows, poses,
                      position=_position_of(position))


def _hand_wobble(rng, intervals, amplitude=0.04) -> sg.Factor:
    """Small rotations (≈ 2°, 0.5–2.5 Hz) of a hand carrying the device, only inside ``intervals``."""
    sines = sg.Sines(rng.uniform(-amplitude, amplitude, size=(3, 3)), rng.uniform(0.5, 2.5, size=3),
                     rng.uniform(0, 2 * np.pi, size=(3, 3)))
    return sg.RotationVector(sg.Product(sg.windows(intervals), sines))


def _hand_translation(rng, intervals) -> sg.Signal:
    """Lift the device 5–15 cm and put it down during each interval, with a few cm of sideways sway (NED)."""
    starts, durations, deltas = [], [], []
    for start, end in intervals:
        lift = rng.uniform(0.05, 0.15)
        half = (end - start) / 2
        starts += [start, start + half]
        durations += [half, half]
        deltas += [(0, 0, -lift), (0, 0, lift)]
    lifts = sg.Ramps(starts, durations, deltas)
    sway = sg.Sines(rng.uniform(-0.03, 0.03, size=(2, 3)) * (1, 1, 0), rng.uniform(0.4, 1.5, size=2),
                    rng.uniform(0, 2 * np.pi, size=(2, 3)))
    return sg.Sum(lifts, sg.Product(sg.windows(intervals), sway))


# ------------------------------------------------------------------ magnetometer dance


def mag_dance(rng, duration, field_direction=(0.5, 0.0, 0.866), **options):
    """Continuous rotation for magnetometer calibration.

    ``coverage="full"``: the device spins (one turn per 3–4 s) about a sensor axis while that axis tilts
    from pointing along the field to pointing against it over the whole ``duration``, so the field
    direction in the sensor frame sweeps a spiral over the whole sphere (≥ 95 % of 100 equal-area cells
    in 60 s). ``"partial"``: full turns in yaw with at most ±20° of tilt from flat
    (a vehicle that cannot be turned over). ``field_direction``: the earth field in NED (any length).
    """
    opts = _options("mag-dance", options, {"coverage": "full"})
    coverage = opts["coverage"]
    sign = rng.choice([-1.0, 1.0], size=2)
    if coverage == "full":
        field = np.asarray(field_direction, float) / np.linalg.norm(field_direction)
        spin = sg.Sum(sg.Linear(rng.uniform(-np.pi, np.pi), sign[0] * 2 * np.pi / rng.uniform(3, 4)),
                      sg.Sines([[0.3]], [rng.uniform(0.1, 0.3)], [[rng.uniform(0, 2 * np.pi)]]))
        polar = sg.Sum(sg.Constant([np.pi / 2]),
                       sg.Sines([[-sign[1] * np.radians(88)]], [0.5 / duration], [[np.pi / 2]]),
                       sg.Sines([[0.1]], [rng.uniform(0.2, 0.4)], [[rng.uniform(0, 2 * np.pi)]]))
        about_field = sg.Sines([[1.0]], [rng.uniform(0.05, 0.15)], [[rng.uniform(0, 2 * np.pi)]])
        # R = Rot(field, γ) · Align(z → field) · Ry(−β) · Rz(−α) · P: the field reads Pᵀ Rz(α) Ry(β) ẑ in the
        # sensor frame, a spiral about the sensor direction Pᵀ ẑ (P random: the hand spins about any axis)
        orientation = sg.Compose(sg.AxisAngle(field, about_field), sg.Fixed(_align(np.array(Z), field)),
                                 sg.AxisAngle((0, 1, 0), sg.Scaled(polar, -1.0)),
                                 sg.AxisAngle(Z, sg.Scaled(spin, -1.0)),
                                 sg.Fixed(rotations.from_scipy(_random_rotation(rng))))
    elif coverage == "partial":
        yaw = sg.Sum(sg.Linear(rng.uniform(-np.pi, np.pi), sign[0] * 2 * np.pi / rng.uniform(15, 25)),
                     sg.Sines([[0.3]], [rng.uniform(0.05, 0.15)], [[rng.uniform(0, 2 * np.pi)]]))
        tilt = np.radians(20) / np.sqrt(2)
        tilts = sg.Sines([[tilt, 0, 0], [0, tilt, 0]], rng.uniform(0.08, 0.2, size=2),
                         rng.uniform(0, 2 * np.pi, size=(2, 3)))
        orientation = sg.Compose(sg.AxisAngle(Z, yaw), sg.Fixed(FLAT), sg.RotationVector(tilts))
    else:
        raise ImutoolError(f"simulate mag-dance: coverage must be 'full' or 'partial', got {coverage!r}")
    position = sg.Sines(rng.uniform(-0.05, 0.05, size=(3, 3)), rng.uniform(0.2, 0.8, size=3),
                        rng.uniform(0, 2 * np.pi, size=(3, 3)))
    return Trajectory(orientation, _from_position(position), duration, position=_position_of(position))


# ------------------------------------------------------------------ figure eight


class _PathHeading(sg.Signal):
    """Heading (rad, NED: from north towards east) of the horizontal velocity of a position signal."""

    dim = 1

    def __init__(self, position: sg.Signal):
        self.position = position

    def evaluate(self, t):
        _, v, a = self.position.evaluate(t)
        heading = np.arctan2(v[:, 1], v[:, 0])[:, None]
        rate = ((v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / (v[:, 0] ** 2 + v[:, 1] ** 2))[:, None]
        return heading, rate, np.full_like(rate, np.nan)


def figure8(rng, duration, **options):
    """Carried flat (z up) along a horizontal figure eight (lemniscate of Gerono, ``size`` m across,
    ``period`` s per loop), facing along the path, banking into the turns and bobbing up and down."""
    opts = _options("figure8", options, {"size": 4.0, "period": None})
    half = float(opts["size"]) / 2
    period = float(opts["period"]) if opts["period"] else rng.uniform(8, 12)
    f = 1 / period
    bob = rng.uniform(0.03, 0.08)
    position = sg.Sines([[half, 0, 0], [0, half / 2, 0], [0, 0, bob]], [f, 2 * f, 3 * f],
                        [[0, 0, 0], [0, 0, 0], [0, 0, rng.uniform(0, 2 * np.pi)]])
    bank = sg.Sines([[-np.radians(rng.uniform(8, 15))]], [f], [[0.0]])
    pitch = sg.Sines([[np.radians(rng.uniform(2, 5))]], [2 * f], [[rng.uniform(0, 2 * np.pi)]])
    orientation = sg.Compose(sg.AxisAngle(Z, _PathHeading(position)), sg.AxisAngle((1, 0, 0), bank),
                             sg.AxisAngle((0, 1, 0), pitch), sg.Fixed(FLAT))
    return Trajectory(orientation, _from_position(position), duration, position=_position_of(position))


# ------------------------------------------------------------------ random motion


def random_motion(rng, duration, **options):
    """Smooth random rotation (a few rad/s at most) about all axes plus random translation (≈ 1–2 m/s²)."""
    opts = _options("random", options, {"intensity": 1.0})
    k = float(opts["intensity"])
    yaw = sg.Sines(k * rng.uniform(0.5, 1.5, size=(3, 1)), rng.uniform(0.02, 0.08, size=3),
                   rng.uniform(0, 2 * np.pi, size=(3, 1)))
    turn = sg.Sines(k * rng.uniform(-0.6, 0.6, size=(4, 3)), rng.uniform(0.05, 0.6, size=4),
                    rng.uniform(0, 2 * np.pi, size=(4, 3)))
    start = rotations.from_scipy(_random_rotation(rng))
    orientation = sg.Compose(sg.AxisAngle(Z, yaw), sg.Fixed(start), sg.RotationVector(turn))
    freq = rng.uniform(0.1, 1.0, size=4)
    acc_amp = k * rng.uniform(-0.8, 0.8, size=(4, 3))
    position = sg.Sines(acc_amp / (2 * np.pi * freq[:, None]) ** 2, freq, rng.uniform(0, 2 * np.pi, size=(4, 3)))
    return Trajectory(orientation, _from_position(position), duration, position=_position_of(position))


def _random_rotation(rng):
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(rng.normal(size=4))


# ------------------------------------------------------------------ walking


def walk(rng, duration, **options):
    """A walker carrying the device flat in front (z up): ``still`` s at rest, then walking at ``speed``
    m/s with ``step_rate`` steps/s (vertical bounce ≈ ±2.5 cm, sway, gait wobble) and a turn of 30–120°
    every ``turn_every`` s on average."""
    opts = _options("walk", options, {"speed": 1.3, "step_rate": None, "turn_every": 8.0, "still": 2.0})
    still = float(opts["still"])
    steps = float(opts["step_rate"]) if opts["step_rate"] else rng.uniform(1.7, 2.0)
    go = sg.Ramps([still], [1.5], [[1.0]])
    turn_starts, turn_durations, turn_deltas = [], [], []
    t = still + rng.uniform(2, 1.5 * opts["turn_every"])
    while t < duration:
        length = rng.uniform(1.5, 2.5)
        turn_starts.append(t)
        turn_durations.append(length)
        turn_deltas.append([rng.choice([-1, 1]) * np.radians(rng.uniform(30, 120))])
        t += length + rng.uniform(0.5, 1.5) * opts["turn_every"]
    heading = sg.Ramps(turn_starts, turn_durations, np.reshape(turn_deltas, (-1, 1)),
                       offset=[rng.uniform(-np.pi, np.pi)])
    phase = rng.uniform(0, 2 * np.pi)
    gait = sg.Sines([[0, np.radians(2), 0], [np.radians(3), 0, np.radians(2)]], [steps, steps / 2],
                    [[0, phase, 0], [phase, 0, phase]])
    orientation = sg.Compose(sg.AxisAngle(Z, heading), sg.RotationVector(sg.Product(go, gait)), sg.Fixed(FLAT))
    speed = sg.Product(go, sg.Sum(sg.Constant([float(opts["speed"])]), sg.Sines([[0.1]], [steps], [[phase]])))
    sway = sg.Product(go, sg.Sines([[0.02]], [steps / 2], [[phase]]))
    bounce = sg.Product(go, sg.Sines([[0.025]], [steps], [[phase + np.pi / 2]]))

    def acceleration(t):
        psi, dpsi, ddpsi = (x[:, 0] for x in heading.evaluate(t))
        v, dv, _ = (x[:, 0] for x in speed.evaluate(t))
        s, ds, dds = (x[:, 0] for x in sway.evaluate(t))
        ahead = np.column_stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)])
        side = np.column_stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)])
        along = dv - 2 * ds * dpsi - s * ddpsi
        across = v * dpsi + dds - s * dpsi ** 2
        acc = along[:, None] * ahead + across[:, None] * side
        acc[:, 2] = bounce.evaluate(t)[2][:, 0]
        return acc

    # the path ∫ v·ahead dt has no closed form: trapezoids on a 1 ms grid (error ≪ 1 µm), interpolated
    grid = np.arange(int(np.ceil(duration * 1000)) + 2) / 1000
    psi_grid = heading.evaluate(grid)[0][:, 0]
    velocity = speed.evaluate(grid)[0][:, 0, None] * np.column_stack([np.cos(psi_grid), np.sin(psi_grid)])
    path = np.concatenate([[[0.0, 0.0]], np.cumsum((velocity[1:] + velocity[:-1]) / 2 * 1e-3, axis=0)])

    def position(t):
        psi = heading.evaluate(t)[0][:, 0]
        side = np.column_stack([-np.sin(psi), np.cos(psi)])
        xy = np.column_stack([np.interp(t, grid, path[:, 0]), np.interp(t, grid, path[:, 1])])
        return np.column_stack([xy + sway.evaluate(t)[0][:, :1] * side, bounce.evaluate(t)[0][:, 0]])

    return Trajectory(orientation, acceleration, duration, [(0.0, still)], position=position)


#: name -> (builder, default duration in s; None = the scenario decides)
SCENARIOS = {
    "static": (static, 60.0),
    "six-pose": (six_pose, None),
    "mag-dance": (mag_dance, 60.0),
    "figure8": (figure8, 60.0),
    "random": (random_motion, 60.0),
    "walk": (walk, 60.0),
}


def build(name: str, rng, duration=None, field_direction=None, **options) -> Trajectory:
    """The trajectory of scenario ``name`` (see :data:`SCENARIOS`); ``field_direction`` (NED) is used by
    mag-dance, which spirals the field direction over the sensor's sphere."""
    if name not in SCENARIOS:
        raise ImutoolError(f"simulate: unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
    builder, default = SCENARIOS[name]
    if duration is not None and not (np.isfinite(duration) and duration > 0):
        raise ImutoolError(f"simulate: duration must be a positive number of seconds, got {duration!r}")
    if name == "mag-dance" and field_direction is not None:
        options["field_direction"] = field_direction
    return builder(rng, default if duration is None else float(duration), **options)
