"""End to end: calibrations fitted from simulated calibration sessions make fusion of another run better.

The same simulated sensor (default SensorErrors) records a magnetometer dance, 18 poses and a still
period; the three calibrations are fitted from those recordings, then `imutool.fuse` runs on a separate
figure-8 recording with and without them. Oracle: the simulator's true orientation.
"""


from imutool.calibration import accel, gyro, mag
from imutool.calibration.model import Calibration
from imutool.fusion import fuse
from imutool.metrics import rmse_deg
from imutool.simulate import simulate


def test_fitted_calibration_improves_fusion():
    cal = Calibration(
        accelerometer=accel.calibrate(simulate("six-pose", seed=21, poses=18).recording, "multi-pose").calibration,
        gyroscope=gyro.calibrate(simulate("static", seed=22, duration=10).recording).calibration,
        magnetometer=mag.calibrate_mag(simulate("mag-dance", seed=23).recording.mag).calibration)
    run = simulate("figure8", seed=24, duration=30)
    raw = rmse_deg(fuse(run.recording).quat, run.truth.quat)
    fitted = rmse_deg(fuse(run.recording, calibration=cal).quat, run.truth.quat)
    ideal = rmse_deg(fuse(run.recording, calibration=run.calibration).quat, run.truth.quat)
    assert fitted["heading"] < raw["heading"] / 3
    assert fitted["heading"] <= ideal["heading"] + 0.5     # as good as the true calibration, within 0.5°
