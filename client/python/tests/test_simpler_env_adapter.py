"""SimplerEnvPolicy against a fake SimplerEnv environment and a fake client (no server needed)."""

import importlib.util
import math
import os

import numpy as np
import pytest

import blurr_client_fakes as fakes
from blurr_client import SimplerEnvPolicy, bridge_state_from_eef_pos, euler_to_axis_angle

EXAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "simpler_bridge_eval.py")


def load_example():
    spec = importlib.util.spec_from_file_location("simpler_bridge_eval", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bridge_episode_through_the_simpler_env_loop():
    client = fakes.FakePolicyClient()
    policy = SimplerEnvPolicy(client, "widowx_bridge", replan_every=4)
    env = fakes.FakeSimplerEnv(max_episode_steps=10)
    success, steps = load_example().run_episode(env, policy, fakes.fake_get_image)
    assert (success, steps) == (False, 10)  # the fake env truncates after 10 steps

    starts, acts = client.of("start"), client.of("act")
    assert len(starts) == 1 and starts[0][2] == "put carrot on plate"
    # A new chunk at steps 0, 4 and 8; each sent the frame of that step to the first camera, with the
    # Bridge proprioception of that step's eef_pos.
    assert len(acts) == 3
    for k, (_, episode_id, images, state) in enumerate(acts):
        assert episode_id == starts[0][1]
        assert list(images) == ["base_0_rgb"]
        assert images["base_0_rgb"].shape == (24, 32, 3) and images["base_0_rgb"][0, 0, 0] == 4 * k
        c = math.sqrt(0.5)
        np.testing.assert_allclose(state, bridge_state_from_eef_pos([0.4 * k, 0.2, 0.3, c, 0, c, 0, 1.0]))
        np.testing.assert_allclose(state[3:7], 0.0, atol=1e-6)  # the top-down pose has rpy 0

    # What the env received, by hand: step t uses row t % 4 of chunk t // 4.
    assert len(env.actions) == 10
    for t, a in enumerate(env.actions):
        n, r = t // 4, t % 4
        np.testing.assert_allclose(a[0:3], [0.01 * (n + 1), 0.001 * r, -0.002], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(a[3:6], [0.1 * r, 0.0, 0.0], atol=1e-6)
        assert a[6] == (1.0 if n % 2 == 0 else -1.0)  # openness 0.9 → +1 open, 0.1 → −1 close

    # A second env episode: the old server episode is ended, a new one started.
    load_example().run_episode(env, policy, fakes.fake_get_image)
    assert ("end", starts[0][1]) in client.calls
    assert len(client.of("start")) == 2 and client.of("start")[1][1] != starts[0][1]
    policy.close()
    assert client.episodes == {}


def test_changed_instruction_replaces_the_episode_and_replans():
    client = fakes.FakePolicyClient()
    policy = SimplerEnvPolicy(client, "widowx_bridge", replan_every=4)
    env = fakes.FakeSimplerEnv(max_episode_steps=8, instructions=("open the drawer", "put the apple in"), switch_at=6)
    load_example().run_episode(env, policy, fakes.fake_get_image)
    starts = client.of("start")
    # Same episode ID, new instruction: the server replaces the episode (design §5).
    assert [s[2] for s in starts] == ["open the drawer", "put the apple in"]
    assert starts[0][1] == starts[1][1]
    # Chunks at steps 0, 4 (old instruction) and 6 (new instruction: fetched at once).
    frames = [images["base_0_rgb"][0, 0, 0] for _, _, images, _ in client.of("act")]
    assert frames == [0, 4, 6]


def test_google_robot_sticky_relative_gripper():
    client = fakes.FakePolicyClient()
    policy = SimplerEnvPolicy(client, "google_robot", replan_every=2, sticky_gripper_num_repeat=3)
    policy.reset("pick coke can")
    image = np.zeros((16, 16, 3), dtype=np.uint8)
    grippers = [float(policy.step(image, "pick coke can")[1]["gripper"][0]) for _ in range(8)]
    # Openness per step: 0.9 0.9 | 0.1 0.1 | 0.9 0.9 | 0.1 0.1 (chunks alternate open / close).
    # t0 sets the reference 0.9 → 0; t1 → 0; t2: 0.9−0.1 = 0.8 triggers (reference 0.1), held for
    # t2, t3, t4 (t4's −0.8 is ignored while sticky); t5: 0.1−0.9 = −0.8 triggers, held t5..t7.
    assert grippers == pytest.approx([0.0, 0.0, 0.8, 0.8, 0.8, -0.8, -0.8, -0.8])


def test_state_fn_camera_and_scale():
    client = fakes.FakePolicyClient(state_dim=3)
    seen = []

    def state_fn(info, *args, **kwargs):
        seen.append((args, kwargs))
        return np.array([1.0, 2.0, 3.0])

    policy = SimplerEnvPolicy(client, "widowx_bridge", camera="left_wrist_0_rgb", state_fn=state_fn, action_scale=0.5)
    policy.reset("task")
    raw, action = policy.step(np.zeros((8, 8, 3), dtype=np.uint8), "task", "positional", eef_pos=7)
    assert seen == [(("positional",), {"eef_pos": 7})]
    _, _, images, state = client.of("act")[0]
    assert list(images) == ["left_wrist_0_rgb"]
    np.testing.assert_array_equal(state, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(action["world_vector"], raw["world_vector"] * 0.5)
    np.testing.assert_allclose(action["rot_axangle"], euler_to_axis_angle(*raw["rotation_delta"]) * 0.5)


def test_default_state_is_zeros_without_8_dim_state():
    client = fakes.FakePolicyClient(state_dim=5)
    policy = SimplerEnvPolicy(client)
    policy.reset("task")
    policy.step(np.zeros((8, 8, 3), dtype=np.uint8), "task", eef_pos=np.ones(8))
    np.testing.assert_array_equal(client.of("act")[0][3], np.zeros(5, dtype=np.float32))


def test_rejects_what_simpler_env_would_not_send():
    client = fakes.FakePolicyClient()
    policy = SimplerEnvPolicy(client)
    policy.reset("task")
    with pytest.raises(ValueError, match="uint8"):
        policy.step(np.zeros((8, 8, 3), dtype=np.float32), "task")
    with pytest.raises(ValueError):
        SimplerEnvPolicy(client, "franka")
    with pytest.raises(ValueError, match="at least 7"):
        SimplerEnvPolicy(fakes.FakePolicyClient(action_dim=6)).reset("task")
    with pytest.raises(ValueError, match="camera"):
        SimplerEnvPolicy(client, camera="nope").reset("task")


def test_visualize_epoch_writes_raw_actions(tmp_path):
    client = fakes.FakePolicyClient()
    policy = SimplerEnvPolicy(client)
    policy.reset("task")
    raws = [policy.step(np.zeros((8, 8, 3), dtype=np.uint8), "task")[0] for _ in range(3)]
    policy.visualize_epoch(raws, [], str(tmp_path / "actions" / "ep0.png"))
    saved = np.load(tmp_path / "actions" / "ep0.npz")
    assert saved["world_vector"].shape == (3, 3) and saved["open_gripper"].shape == (3, 1)


def test_example_evaluate_counts_successes():
    client = fakes.FakePolicyClient()
    policy = SimplerEnvPolicy(client)
    example = load_example()
    made = []

    def make_env(task):
        made.append(task)
        return fakes.FakeSimplerEnv(max_episode_steps=6, success_at=5 if task == example.BRIDGE_TASKS[0] else None)

    results = example.evaluate(make_env, fakes.fake_get_image, policy, example.BRIDGE_TASKS, 2, 50, log=lambda s: None)
    assert made == list(example.BRIDGE_TASKS)
    assert results[example.BRIDGE_TASKS[0]] == (2, 2)
    assert all(results[t] == (0, 2) for t in example.BRIDGE_TASKS[1:])


def test_example_skips_without_simpler_env(capsys):
    try:
        import simpler_env  # noqa: F401

        pytest.skip("SimplerEnv is installed here: the skip path does not apply")
    except ImportError:
        pass
    assert load_example().main(["--episodes", "1"]) == 0
    assert "SimplerEnv is not installed" in capsys.readouterr().out
