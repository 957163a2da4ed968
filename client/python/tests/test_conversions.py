"""SimplerEnv conversions checked against values computed by hand (no server needed)."""

import math

import numpy as np
import pytest

from blurr_client import (
    StickyGripper,
    bridge_gripper,
    bridge_state_from_eef_pos,
    euler_to_axis_angle,
    process_action,
    to_bridge_env_actions,
)
from blurr_client.simpler_env import BRIDGE_DEFAULT_ROT, matrix_to_euler, quat_to_matrix


def rot(roll, pitch, yaw):
    """Rz(yaw)·Ry(pitch)·Rx(roll), written out from the elementary rotations."""
    cx, sx = math.cos(roll), math.sin(roll)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cz, sz = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rodrigues(v):
    """Rotation matrix of a rotation vector (an independent path back from axis-angle)."""
    theta = np.linalg.norm(v)
    if theta == 0:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


@pytest.mark.parametrize(
    "rpy, expected",
    [
        ((0.3, 0.0, 0.0), [0.3, 0.0, 0.0]),  # a pure roll is a rotation about x
        ((0.0, 0.5, 0.0), [0.0, 0.5, 0.0]),
        ((0.0, 0.0, -0.2), [0.0, 0.0, -0.2]),
        ((0.0, 0.0, 0.0), [0.0, 0.0, 0.0]),  # identity → zero vector
        # roll 90° then yaw 90° is the cyclic permutation x→y→z→x: 120° about (1,1,1)/√3,
        # i.e. each component 2π/3/√3 = 1.2091995761561452.
        ((math.pi / 2, 0.0, math.pi / 2), [1.2091995761561452] * 3),
        # transforms3d's angle is 2·acos(w) ∈ [0, 2π], not wrapped to (−π, π]: roll 4 rad stays 4.
        ((4.0, 0.0, 0.0), [4.0, 0.0, 0.0]),
    ],
)
def test_euler_to_axis_angle_hand_values(rpy, expected):
    np.testing.assert_allclose(euler_to_axis_angle(*rpy), expected, atol=1e-12)


def test_euler_to_axis_angle_is_the_same_rotation():
    rng = np.random.default_rng(7)
    for _ in range(50):
        rpy = rng.uniform(-1.2, 1.2, size=3)
        v = euler_to_axis_angle(*rpy)
        np.testing.assert_allclose(rodrigues(v), rot(*rpy), atol=1e-12)


def test_euler_to_axis_angle_nan_in_nan_out():
    assert np.all(np.isnan(euler_to_axis_angle(float("nan"), 0.0, 0.0)))


def test_bridge_gripper_binarizes_at_half():
    # +1 open above 0.5 (strictly), −1 close otherwise.
    np.testing.assert_array_equal(bridge_gripper([0.9]), [1.0])
    np.testing.assert_array_equal(bridge_gripper([0.51]), [1.0])
    np.testing.assert_array_equal(bridge_gripper([0.5]), [-1.0])
    np.testing.assert_array_equal(bridge_gripper([0.2]), [-1.0])
    np.testing.assert_array_equal(bridge_gripper([-0.3]), [-1.0])


def test_sticky_gripper_sequence():
    # Worked by hand with num_repeat = 3 (reference = first openness, then the triggering one):
    #   openness 1.0 → 0 (first step)          1.0 → 0            0.9 → 1.0−0.9 = 0.1
    #   0.2 → 0.8 > 0.5 triggers, sticky ×3    0.2 → 0.8          0.2 → 0.8 (third repeat, released)
    #   0.2 → ref 0.2 − 0.2 = 0                0.9 → −0.7 triggers (open)   0.9 → −0.7   0.9 → −0.7
    #   0.9 → 0
    g = StickyGripper(num_repeat=3)
    openness = [1.0, 1.0, 0.9, 0.2, 0.2, 0.2, 0.2, 0.9, 0.9, 0.9, 0.9]
    expected = [0.0, 0.0, 0.1, 0.8, 0.8, 0.8, 0.0, -0.7, -0.7, -0.7, 0.0]
    got = [float(g(np.array([o]))[0]) for o in openness]
    np.testing.assert_allclose(got, expected, atol=1e-12)
    g.reset()
    assert float(g(np.array([0.0]))[0]) == 0.0  # reset forgets the reference


def test_process_action_bridge():
    row = np.array([0.01, -0.02, 0.03, 0.3, 0.0, 0.0, 0.8, 123.0], dtype=np.float32)
    raw, action = process_action(row, "widowx_bridge", action_scale=2.0)
    np.testing.assert_allclose(raw["world_vector"], [0.01, -0.02, 0.03], rtol=1e-6)
    np.testing.assert_allclose(raw["rotation_delta"], [0.3, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(raw["open_gripper"], [0.8], rtol=1e-6)
    np.testing.assert_allclose(action["world_vector"], [0.02, -0.04, 0.06], rtol=1e-6)
    np.testing.assert_allclose(action["rot_axangle"], [0.6, 0.0, 0.0], rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(action["gripper"], [1.0])
    np.testing.assert_array_equal(action["terminate_episode"], [0.0])
    for key in ("world_vector", "rot_axangle"):
        assert action[key].shape == (3,)
    assert action["gripper"].shape == (1,)


def test_process_action_rejects_short_rows_and_bad_setups():
    with pytest.raises(ValueError):
        process_action(np.zeros(6), "widowx_bridge")
    with pytest.raises(ValueError):
        process_action(np.zeros(7), "franka")


def test_to_bridge_env_actions_batched():
    a = np.array(
        [[0.1, 0.2, 0.3, 0.0, 0.0, -0.2, 0.7], [-0.1, 0.0, 0.05, math.pi / 2, 0.0, math.pi / 2, 0.1]],
        dtype=np.float32,
    )
    out = to_bridge_env_actions(a)
    assert out.shape == (2, 7) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], [0.1, 0.2, 0.3, 0.0, 0.0, -0.2, 1.0], atol=1e-6)
    np.testing.assert_allclose(out[1], [-0.1, 0.0, 0.05, 1.2091996, 1.2091996, 1.2091996, -1.0], atol=1e-6)


def test_quat_and_euler_helpers():
    # 90° about z: (cos45°, 0, 0, sin45°) → [[0,−1,0],[1,0,0],[0,0,1]].
    c = math.sqrt(0.5)
    np.testing.assert_allclose(quat_to_matrix([c, 0, 0, c]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_euler(rot(0.1, -0.2, 0.3)), [0.1, -0.2, 0.3], atol=1e-12)


def test_bridge_state_from_eef_pos():
    # The top-down pose is Ry(90°) = BRIDGE_DEFAULT_ROT: quaternion (cos45°, 0, sin45°, 0) → rpy 0.
    c = math.sqrt(0.5)
    np.testing.assert_allclose(quat_to_matrix([c, 0, c, 0]), BRIDGE_DEFAULT_ROT, atol=1e-12)
    s = bridge_state_from_eef_pos([0.1, 0.2, 0.3, c, 0.0, c, 0.0, 0.75])
    assert s.dtype == np.float32 and s.shape == (8,)
    np.testing.assert_allclose(s, [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.75], atol=1e-6)
    # The identity quaternion is Ry(−90°) away from top-down: pitch −π/2.
    s = bridge_state_from_eef_pos([0, 0, 0, 1, 0, 0, 0, 0.0])
    np.testing.assert_allclose(s[3:6], [0.0, -math.pi / 2, 0.0], atol=1e-6)
    with pytest.raises(ValueError):
        bridge_state_from_eef_pos([0.0] * 7)
