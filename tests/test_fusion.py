"""Fusion kernels and fuse(): conventions against scipy, peer libraries as oracles, closed-form truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imutool import metrics, rotations
from imutool.errors import ImutoolError
from imutool.fusion import ecompass, fuse, madgwick, mahony, triad
from imutool.fusion.arrays import positive_w
from imutool.fusion import vqf as vqf_module
from imutool.recording import Recording

G = 9.80665
FIELD_NED = np.array([20.0, 0.0, 45.0])  # µT, north and down components (dip ≈ 66°)


def simulate(n=3000, dt=0.01, bias=(0.0, 0.0, 0.0), noise=0.0, seed=0, start=(0.0, 0.0, 0.0)):
    """(Recording, truth NED quaternions): smooth rotation integrated exactly, noiseless or with white noise.

    Sample k's gyro is the constant body rate over (t[k-1], t[k]], acc = Rᵀ(0, 0, −g), mag = Rᵀ·FIELD_NED.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    omega = np.stack([0.8 * np.sin(0.7 * t), 0.6 * np.cos(0.5 * t), 0.5 * np.sin(0.3 * t + 1)], axis=1)
    steps = Rotation.from_rotvec(omega * dt)
    rot = [Rotation.from_euler("ZYX", start, degrees=True)]
    for k in range(1, n):
        rot.append(rot[-1] * steps[k])
    rot = Rotation.concatenate(rot)
    acc = rot.inv().apply([0.0, 0.0, -G])
    mag = rot.inv().apply(FIELD_NED)
    gyr = omega + np.asarray(bias)
    if noise:
        gyr = gyr + rng.normal(0, noise, gyr.shape)
        acc = acc + rng.normal(0, 10 * noise, acc.shape)
        mag = mag + rng.normal(0, 50 * noise, mag.shape)
    return Recording(t, acc, gyr, mag, t.copy()), rotations.from_scipy(rot)


def angle_deg(q1, q2):
    """Angle (deg) of q1 ⊗ q2⁻¹, precise near zero (atan2 of the vector and scalar parts)."""
    e = rotations.multiply(q1, rotations.conjugate(q2))
    return np.degrees(2 * np.arctan2(np.linalg.norm(e[..., 1:], axis=-1), np.abs(e[..., 0])))


# --- conventions -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kernel", ["madgwick", "mahony"])
def test_pure_gyro_integration_matches_scipy(kernel):
    """No correction: body rate ω for time T → q0 ⊗ exp(ωT) (Hamilton, body→earth)."""
    n, dt, w = 2000, 0.001, np.array([0.3, -0.5, 1.1])
    q0 = rotations.from_euler_deg(10, -20, 30)
    gyr, acc = np.tile(w, (n, 1)), np.full((n, 3), np.nan)
    run = madgwick if kernel == "madgwick" else mahony
    quat = run(gyr, acc, dt=dt, q0=q0)
    want = rotations.from_scipy(rotations.to_scipy(q0) * Rotation.from_rotvec(w * (n - 1) * dt))
    assert angle_deg(quat[-1], want) < 1e-3


# sensor lying flat, z up, x north: NED = 180° about x, ENU = +90° about z
FLAT = {"ned": [0.0, 1.0, 0.0, 0.0], "enu": [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]}


@pytest.mark.parametrize("algorithm", ["madgwick", "mahony", "vqf", "ecompass"])
@pytest.mark.parametrize("frame", ["ned", "enu"])
def test_flat_sensor_orientation_in_each_frame(algorithm, frame):
    n = 500
    t = np.arange(n) * 0.01
    acc = np.tile([0.0, 0.0, G], (n, 1))
    mag = np.tile([FIELD_NED[0], 0.0, -FIELD_NED[2]], (n, 1))
    rec = Recording(t, acc, np.zeros((n, 3)), mag, t)
    ori = fuse(rec, algorithm, frame=frame)
    assert ori.frame == frame
    assert angle_deg(ori.quat[-1], FLAT[frame]) < 0.05


def test_ecompass_kernel_matches_triad_and_holds_untrusted_samples():
    rec, truth = simulate(n=400)
    acc = rec.acc.copy()
    acc[100:110] *= 1.5           # |acc| = 1.5 g: not trusted
    acc[200] = np.nan
    quat = ecompass(acc, rec.mag)
    ref = triad(rec.acc, rec.mag)
    good = np.ones(len(acc), bool)
    good[100:110] = good[200] = False
    assert np.all(angle_deg(quat[good], ref[good]) < 1e-5)
    assert np.all(angle_deg(quat[good], truth[good]) < 1e-5)
    assert np.allclose(quat[100:110], quat[99]) and np.allclose(quat[200], quat[199])


def test_ned_and_enu_are_the_same_orientation():
    rec, _ = simulate(n=800, noise=0.01)
    for name in ("madgwick", "mahony", "vqf"):
        ned, enu = fuse(rec, name, frame="ned"), fuse(rec, name, frame="enu")
        assert np.all(angle_deg(rotations.change_frame(ned.quat, "ned", "enu"), enu.quat) < 1e-9)


# --- accuracy with closed-form truth ---------------------------------------------------------------------

@pytest.mark.parametrize("algorithm,params", [("madgwick", {}), ("madgwick", {"variant": "xio"}),
                                              ("mahony", {}), ("vqf", {})])
def test_tracks_simulated_truth(algorithm, params):
    rec, truth = simulate(noise=0.002)
    ori = fuse(rec, algorithm, **params)
    assert np.sqrt(np.mean(angle_deg(ori.quat, truth)[500:] ** 2)) < 1.0


@pytest.mark.parametrize("run,gain", [(madgwick, {"beta": 0.3}), (mahony, {"kp": 5.0, "ki": 0.0})])
def test_converges_from_a_wrong_initial_orientation(run, gain):
    rec, truth = simulate(n=3000)
    wrong = rotations.multiply(truth[0], rotations.from_euler_deg(60, -40, 120))
    quat = run(rec.gyr, rec.acc, rec.mag, time=rec.time, q0=wrong, **gain)
    assert angle_deg(quat[0], truth[0]) > 100
    assert np.max(angle_deg(quat[-500:], truth[-500:])) < 1.0


def test_mahony_integral_estimates_gyro_bias():
    bias = np.array([0.02, -0.015, 0.01])
    rec, truth = simulate(n=20000, bias=bias)
    integral = np.zeros(3)
    quat = mahony(rec.gyr, rec.acc, rec.mag_held(), time=rec.time, kp=1.0, ki=0.1, integral=integral)
    assert np.allclose(integral, -bias, atol=1e-3)
    plain = mahony(rec.gyr, rec.acc, rec.mag_held(), time=rec.time, kp=1.0, ki=0.0)
    assert np.mean(angle_deg(quat, truth)[-2000:]) < 0.2 * np.mean(angle_deg(plain, truth)[-2000:])


def test_madgwick_zeta_estimates_gyro_bias():
    """The report's drift compensation (§3.6): the bias state converges to the simulated gyro bias."""
    bias = np.array([0.02, -0.015, 0.01])
    rec, _ = simulate(n=20000, bias=bias)
    estimate = np.zeros(3)
    madgwick(rec.gyr, rec.acc, rec.mag, time=rec.time, beta=0.1, zeta=0.005, bias=estimate)
    assert np.allclose(estimate, bias, atol=1.5e-3)
    untouched = np.zeros(3)
    madgwick(rec.gyr, rec.acc, rec.mag, time=rec.time, bias=untouched)
    assert not untouched.any()


# --- oracles: the peer libraries on identical input -------------------------------------------------------

def oracle_input(n=1500):
    rec, _ = simulate(n=n, noise=0.02, seed=3)
    return rec.gyr, rec.acc, rec.mag, 0.01


@pytest.mark.parametrize("with_mag", [True, False])
def test_madgwick_paper_matches_ahrs(with_mag):
    """ahrs' Madgwick is the report's equations; its earth frame is effectively NWU (ours natively too)."""
    from ahrs.filters import Madgwick

    gyr, acc, mag, dt = oracle_input()
    q0 = rotations.change_frame(triad(acc[0], mag[0])[0], "ned", "nwu")
    peer = Madgwick(gain=0.1, Dt=dt)
    ref = [q0]
    for k in range(1, len(gyr)):
        ref.append(peer.updateMARG(ref[-1], gyr[k], acc[k], mag[k], dt) if with_mag
                   else peer.updateIMU(ref[-1], gyr[k], acc[k], dt))
    ours = madgwick(gyr, acc, mag if with_mag else None, dt=dt, beta=0.1, q0=q0, frame="nwu")
    assert np.max(angle_deg(ours, np.array(ref))) < 1e-8


def test_madgwick_xio_differs_from_paper_only_in_the_field_reference():
    """x-io keeps bx/bz in `_2bx/_2bz`: the same as the paper with a field reference of half length,
    i.e. a paper filter fed a magnetometer twice as long. 6D the two are identical."""
    gyr, acc, mag, dt = oracle_input()
    xio6 = madgwick(gyr, acc, None, dt=dt, variant="xio")
    assert np.max(angle_deg(xio6, madgwick(gyr, acc, None, dt=dt))) < 1e-12
    xio, paper = madgwick(gyr, acc, mag, dt=dt, variant="xio"), madgwick(gyr, acc, mag, dt=dt)
    assert np.max(angle_deg(xio, paper)) > 0.05


@pytest.mark.parametrize("with_mag", [True, False])
def test_mahony_matches_ahrs(with_mag):
    """ahrs' Mahony 9D puts the field reference on y (ENU); the filter is frame-equivariant."""
    from ahrs.filters import Mahony

    gyr, acc, mag, dt = oracle_input()
    q0 = triad(acc[0], mag[0], frame="enu")[0]
    peer = Mahony(k_P=0.7, k_I=0.05, Dt=dt)
    ref = [q0]
    for k in range(1, len(gyr)):
        ref.append(peer.updateMARG(ref[-1], gyr[k], acc[k], mag[k], dt) if with_mag
                   else peer.updateIMU(ref[-1], gyr[k], acc[k], dt))
    ours = mahony(gyr, acc, mag if with_mag else None, dt=dt, kp=0.7, ki=0.05, q0=q0, frame="enu")
    assert np.max(angle_deg(ours, np.array(ref))) < 1e-8


def test_mahony_6d_matches_imufusion():
    """x-io Fusion's AHRS 6D is Mahony's proportional feedback (gain = Kp) once start-up and rejection are
    off. Fusion computes in float32, hence the tolerance. Its 9D feedback uses only the heading of the
    field (not Mahony's full field direction), a different algorithm, so 9D is not compared."""
    import imufusion

    gyr, acc, mag, dt = oracle_input()
    q0 = rotations.change_frame(triad(acc[0], mag[0])[0], "ned", "nwu")
    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_NWU  # the constructor keyword is ignored in 1.3.3
    settings.gain, settings.gyroscope_range = 0.5, 0.0
    settings.acceleration_rejection, settings.magnetic_rejection = 0.0, 0.0
    peer = imufusion.Ahrs()
    peer.set_settings(settings)
    peer.skip_startup()
    peer.set_sample_period(dt)
    peer.set_quaternion(q0)
    ref = [q0]
    for k in range(1, len(gyr)):
        peer.update_no_magnetometer(np.degrees(gyr[k]), acc[k] / G)  # deg/s and g
        ref.append(peer.get_quaternion())
    ours = mahony(gyr, acc, None, dt=dt, kp=0.5, ki=0.0, q0=q0, frame="nwu")
    assert np.max(angle_deg(ours, np.array(ref))) < 0.02


def test_vqf_wrapper_is_vqf():
    import vqf

    gyr, acc, mag, dt = oracle_input()
    # the package's own sign convention differs: compared with w >= 0 (the same rotations)
    direct = positive_w(vqf.VQF(dt).updateBatch(gyr, acc, mag)["quat9D"])
    ours = vqf_module.vqf(gyr, acc, mag, dt, frame="enu")
    assert np.max(np.abs(ours - direct)) < 1e-12
    time = np.arange(len(gyr)) * dt
    rec = Recording(time, acc, gyr, mag, time)
    direct = positive_w(vqf.VQF(np.median(np.diff(time))).updateBatch(gyr, acc, mag)["quat9D"])  # median step
    assert np.max(np.abs(fuse(rec, "vqf", frame="enu").quat - direct)) < 1e-12


# --- fuse(): magnetometer rate, gaps, NaN, calibration, bad input ---------------------------------------------

def test_magnetometer_at_its_own_rate_is_held_not_invented():
    rec, truth = simulate(n=2000, noise=0.002)
    slow = Recording(rec.time, rec.acc, rec.gyr, rec.mag[::4], rec.time[::4])
    ori = fuse(slow, "madgwick")
    held = np.repeat(rec.mag[::4], 4, axis=0)
    assert np.array_equal(slow.mag_held(), held)
    assert np.array_equal(ori.quat, madgwick(rec.gyr, rec.acc, held, time=rec.time))


def test_gap_reinitialises_and_is_reported():
    rec, truth = simulate(n=2000)
    keep = np.r_[0:1000, 1300:2000]  # 3 s missing, during which the sensor kept turning
    time = rec.time[keep].copy()
    gap = Recording(time, rec.acc[keep], rec.gyr[keep], rec.mag[keep], time.copy())
    ori = fuse(gap, "madgwick", restart_gap=0.5)
    assert ori.meta["restarts"] == [pytest.approx(13.0)]
    assert angle_deg(ori.quat[1000], truth[1300]) < 1e-6  # fresh TRIAD start at the first sample after
    no_restart = fuse(gap, "madgwick", restart_gap=10)
    assert no_restart.meta["restarts"] == [] and angle_deg(no_restart.quat[1000], truth[1300]) > 5
    assert fuse(gap, "madgwick").meta["restart_gap"] == 0.5
    slow = Recording(rec.time[::20], rec.acc[::20], rec.gyr[::20], rec.mag[::20], rec.time[::20])  # 5 Hz
    assert fuse(slow, "madgwick").meta["restarts"] == [] and fuse(slow).meta["restart_gap"] == pytest.approx(2.0)


def test_nan_samples_hold_or_skip_and_never_poison():
    rec, truth = simulate(n=2000, noise=0.002)
    gyr, acc, mag = rec.gyr.copy(), rec.acc.copy(), rec.mag.copy()
    gyr[500:510] = np.nan
    acc[800:900] = np.nan
    mag[1200:1300] = np.nan
    acc[0] = np.nan
    bad = Recording(rec.time, acc, gyr, mag, rec.time)
    for name in ("madgwick", "mahony", "vqf"):
        ori = fuse(bad, name)
        assert np.all(np.isfinite(ori.quat[1:])), name
    ori = fuse(bad, "madgwick")
    assert np.isnan(ori.quat[0]).all() and ori.meta["unknown"] == 1
    assert ori.meta["nan_gyr"] == 10 and ori.meta["nan_acc"] == 101
    assert np.allclose(ori.quat[500:510], ori.quat[499])
    assert np.max(angle_deg(ori.quat[1500:], truth[1500:])) < 1.0


def test_calibration_is_applied_first_and_the_recording_is_untouched():
    from imutool.calibration.model import Calibration, GyroCalibration

    offset = np.array([0.05, -0.03, 0.02])
    rec, truth = simulate(n=1500)
    biased = Recording(rec.time, rec.acc, rec.gyr + offset, rec.mag, rec.mag_time)
    raw = biased.gyr.copy()
    cal = Calibration(gyroscope=GyroCalibration(offset))
    ori = fuse(biased, "mahony", calibration=cal, ki=0.0)
    assert np.array_equal(biased.gyr, raw)
    assert np.max(angle_deg(ori.quat, fuse(rec, "mahony", ki=0.0).quat)) < 1e-9


def test_mag_false_runs_6d_and_missing_mag_is_an_error():
    rec, _ = simulate(n=300)
    six = fuse(rec, "madgwick", mag=False)
    assert six.meta["mag"] is False
    assert np.array_equal(six.quat, madgwick(rec.gyr, rec.acc, None, time=rec.time))
    imu_only = Recording(rec.time, rec.acc, rec.gyr)
    assert fuse(imu_only, "madgwick").meta["mag"] is False
    with pytest.raises(ImutoolError, match="no magnetometer"):
        fuse(imu_only, "madgwick", mag=True)
    with pytest.raises(ImutoolError, match="no magnetometer"):
        fuse(imu_only, "ecompass")


@pytest.mark.parametrize("call,message", [
    (lambda r: fuse(r, "kalman9000"), "unknown algorithm 'kalman9000'"),
    (lambda r: fuse(r, "madgwick", gain=1), "unknown parameter 'gain'"),
    (lambda r: fuse(r, "madgwick", beta=-1), "beta=-1.0 is outside"),
    (lambda r: fuse(r, "madgwick", variant="v2"), "variant must be one of"),
    (lambda r: fuse(r, frame="xyz"), "unknown earth frame"),
    (lambda r: fuse(r, "ecompass", min_g=1.2, max_g=1.1), "min_g"),
    (lambda r: madgwick(r.gyr, r.acc, dt=0.0), "dt must be positive"),
    (lambda r: madgwick(r.gyr, r.acc, dt=np.r_[0.0, -0.01, np.full(len(r) - 2, 0.01)]), "at sample 1"),
    (lambda r: fuse(r, "vqf", restart_gap=0), "restart_gap must be positive"),
    (lambda r: madgwick(r.gyr[:, :2], r.acc, dt=0.01), r"gyr: expected shape \(N, 3\)"),
    (lambda r: madgwick(np.where(np.arange(len(r))[:, None] == 7, np.inf, r.gyr), r.acc, dt=0.01),
     "infinite value at sample 7"),
])
def test_bad_input_is_a_one_line_error(call, message):
    rec, _ = simulate(n=50)
    with pytest.raises(ImutoolError, match=message) as info:
        call(rec)
    assert "\n" not in str(info.value)


def spoiled(rec, **changes):
    """(gyr, acc, mag, dt) copies of ``rec``'s arrays with ``changes``: name=(sample, value) sets that row."""
    arrays = {"gyr": rec.gyr.copy(), "acc": rec.acc.copy(), "mag": rec.mag.copy(), "dt": np.full(len(rec), 0.01)}
    for name, (sample, value) in changes.items():
        arrays[name.rstrip("_")][sample] = value
    return arrays["gyr"], arrays["acc"], arrays["mag"], arrays["dt"]


@pytest.mark.parametrize("run,uses_mag", [
    (lambda g, a, m, dt: madgwick(g, a, m, dt=dt), True),
    (lambda g, a, m, dt: madgwick(g, a, m, dt=dt, variant="xio", frame="nwu"), True),
    (lambda g, a, m, dt: madgwick(g, a, None, dt=dt), False),
    (lambda g, a, m, dt: mahony(g, a, m, dt=dt, ki=0.01), True),
    (lambda g, a, m, dt: mahony(g, a, None, dt=dt), False),
], ids=["madgwick", "madgwick-xio", "madgwick-6d", "mahony", "mahony-6d"])
@pytest.mark.parametrize("changes,message", [
    ({"gyr": (7, np.inf)}, "gyr: infinite value at sample 7"),
    ({"acc": (13, -np.inf)}, "acc: infinite value at sample 13"),
    ({"mag": (21, np.inf)}, "mag: infinite value at sample 21"),
    ({"gyr": (0, np.inf)}, "gyr: infinite value at sample 0"),          # the start sample: not run by the kernel
    ({"acc": (0, np.inf)}, "acc: infinite value at sample 0"),          # no TRIAD from it: the filter starts at 1
    ({"gyr": (30, np.nan), "acc": (30, np.inf)}, "acc: infinite value at sample 30"),   # a held sample
    ({"acc": (30, np.nan), "mag": (30, np.inf)}, "mag: infinite value at sample 30"),   # a gyro-only sample
    ({"gyr": (40, np.inf), "acc_": (10, np.inf)}, "acc: infinite value at sample 10"),  # the first bad sample
    ({"dt": (17, 0.0)}, r"dt must be positive and finite, got 0.0 at sample 17"),
    ({"dt": (17, -0.01)}, r"dt must be positive and finite, got -0.01 at sample 17"),
    ({"dt": (17, np.nan)}, r"dt must be positive and finite, got nan at sample 17"),
    ({"dt": (17, np.inf), "gyr": (17, np.nan)}, r"dt must be positive and finite, got inf at sample 17"),
    ({"dt": (1, 0.0), "acc": (0, np.nan)}, r"got 0.0 at sample 1"),   # before the filter's start
])
def test_bad_sample_is_an_error_naming_the_array_and_sample(run, uses_mag, changes, message):
    rec, _ = simulate(n=60)
    gyr, acc, mag, dt = spoiled(rec, **changes)
    if message.startswith("mag") and not uses_mag:   # 6D: the magnetometer is not an input
        assert np.isfinite(run(gyr, acc, mag, dt)[1:]).all()
        return
    with pytest.raises(ImutoolError, match=message) as info:
        run(gyr, acc, mag, dt)
    assert "\n" not in str(info.value)


def test_first_dt_is_not_used_and_a_scalar_dt_is_every_step():
    rec, _ = simulate(n=200, noise=0.002)
    for run in (madgwick, mahony):
        per_sample = run(rec.gyr, rec.acc, rec.mag, dt=np.r_[np.nan, np.full(len(rec) - 1, 0.01)])
        assert np.array_equal(per_sample, run(rec.gyr, rec.acc, rec.mag, dt=0.01))
        assert np.max(angle_deg(per_sample, run(rec.gyr, rec.acc, rec.mag, time=rec.time))) < 1e-9
    with pytest.raises(ImutoolError, match="dt must be positive and finite, got -0.01 at sample 1"):
        mahony(rec.gyr, rec.acc, rec.mag, dt=-0.01)
    with pytest.raises(ImutoolError, match=r"dt: expected a scalar or shape \(200,\), got \(3,\)"):
        madgwick(rec.gyr, rec.acc, rec.mag, dt=[0.01, 0.01, 0.01])


@pytest.mark.parametrize("name,sample", [("acc", 9), ("mag", 9), ("acc", 0), ("mag", 199)])
def test_ecompass_names_an_infinite_sample(name, sample):
    rec, _ = simulate(n=200)
    arrays = {"acc": rec.acc.copy(), "mag": rec.mag.copy()}
    arrays[name][sample, 1] = -np.inf
    with pytest.raises(ImutoolError, match=f"{name}: infinite value at sample {sample}"):
        ecompass(arrays["acc"], arrays["mag"])


@pytest.mark.parametrize("algorithm", ["madgwick", "mahony", "ecompass"])
def test_fuse_command_names_an_infinite_value_in_a_csv(tmp_path, algorithm):
    from conftest import run_imutool

    rec, _ = simulate(n=50)
    import imutool
    imutool.save(rec, tmp_path / "run.csv")
    lines = (tmp_path / "run.csv").read_text().splitlines()
    header, row = lines[0].split(","), lines[1 + 12].split(",")
    row[header.index("ay")] = "inf"
    lines[1 + 12] = ",".join(row)
    (tmp_path / "inf.csv").write_text("\n".join(lines) + "\n")
    proc = run_imutool("fuse", tmp_path / "inf.csv", "-a", algorithm, "-o", tmp_path / "o.csv")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.count("\n") == 1 and "inf.csv" in proc.stderr and "line 14: column 'ay': infinite value 'inf'" in proc.stderr
    assert not (tmp_path / "o.csv").exists()


def test_registry_lists_every_module_present_and_skips_missing_ones(monkeypatch):
    from imutool.fusion import registry

    assert {"madgwick", "mahony", "vqf", "ecompass"} <= set(registry.algorithms())
    assert registry.get().name == registry.default()
    monkeypatch.setattr(registry, "MODULES", ("madgwick", "not_built_yet"))
    registry.algorithms.cache_clear()
    try:
        assert list(registry.algorithms()) == ["madgwick"]
    finally:
        monkeypatch.undo()
        registry.algorithms.cache_clear()


def test_duplicate_timestamp_is_an_error_naming_the_sample():
    rec, _ = simulate(n=50)
    time = rec.time.copy()
    time[20] = time[19]
    dup = Recording(time, rec.acc, rec.gyr)
    with pytest.raises(ImutoolError, match="duplicate timestamp.* at sample 20"):
        fuse(dup, "madgwick")
