import numpy as np
from scipy.spatial.transform import Rotation

from imutool import rotations


def test_quaternion_order_and_direction_match_scipy():
    rng = np.random.default_rng(0)
    q = rotations.normalize(rng.normal(size=(50, 4)))
    v = rng.normal(size=(50, 3))
    scipy_rot = Rotation.from_quat(q[:, [1, 2, 3, 0]])   # scipy is scalar-last
    # q ⊗ v ⊗ q* computed with the Hamilton product, independent of scipy
    vq = np.concatenate([np.zeros((50, 1)), v], axis=1)
    rotated = rotations.multiply(rotations.multiply(q, vq), rotations.conjugate(q))[:, 1:]
    assert np.allclose(rotated, scipy_rot.apply(v))
    assert np.allclose(rotations.rotate(q, v), rotated)


def test_euler_is_yaw_pitch_roll_in_degrees():
    q = rotations.from_euler_deg(roll=10.0, pitch=-20.0, yaw=30.0)
    expected = Rotation.from_euler("z", 30, degrees=True) * Rotation.from_euler("y", -20, degrees=True) \
        * Rotation.from_euler("x", 10, degrees=True)
    assert np.allclose(rotations.to_scipy(q).as_matrix(), expected.as_matrix())
    assert np.allclose(rotations.euler_deg(q[None]), [[10.0, -20.0, 30.0]])


def test_frame_change_maps_axes():
    identity = np.array([[1.0, 0, 0, 0]])
    # a body aligned with NED: its x (north) is ENU's y, its z (down) is ENU's -z
    q_enu = rotations.change_frame(identity, "ned", "enu")
    assert np.allclose(rotations.rotate(q_enu, [[1, 0, 0], [0, 0, 1]]), [[0, 1, 0], [0, 0, -1]])
    q_from_nwu = rotations.change_frame(identity, "nwu", "enu")
    assert np.allclose(rotations.rotate(q_from_nwu, [[1, 0, 0], [0, 1, 0]]), [[0, 1, 0], [-1, 0, 0]])
    round_trip = rotations.change_frame(rotations.change_frame(identity, "ned", "nwu"), "nwu", "ned")
    assert np.allclose(np.abs(round_trip), np.abs(identity))
