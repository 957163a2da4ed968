"""The Python client against the real blurr-server (--synthetic pi0-tiny) on a free loopback port:
a full episode, BatchAct, StreamAct, bad input → the right code, and the adapters end to end.

The server is $BLURR_BUILD_DIR/server/blurr-server (default <repo>/build); these tests skip,
saying so, when it is not built. The child process is always killed.
"""

import os
import queue
import subprocess
import threading
import time

import grpc
import numpy as np
import pytest

import blurr_client_fakes as fakes
from blurr_client import ManiSkillBatchPolicy, PolicyClient, PolicyError, SimplerEnvPolicy

SERVER = os.path.join(fakes.build_dir(), "server", "blurr-server")


def _read_lines(stream, out):
    for line in iter(stream.readline, ""):
        out.put(line)
    out.put(None)


@pytest.fixture(scope="module")
def server():
    if not os.access(SERVER, os.X_OK):
        pytest.skip(f"{SERVER} is not built (build target blurr-server, or set BLURR_BUILD_DIR)")
    proc = subprocess.Popen(
        # Two CPU engines: episodes are placed on either, so every test also runs through routing;
        # each engine runs up to 4 queued Acts of different episodes as one model pass, and queues
        # at most 16 requests (a lock-step step of more envs is still admitted whole).
        [SERVER, "--synthetic", "pi0-tiny", "--seed", "7", "--device", "cpu:0,cpu:1", "--listen", "127.0.0.1:0",
         "--metrics_listen", "127.0.0.1:0", "--max_batch", "4", "--max_queue", "16"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        lines: "queue.Queue" = queue.Queue()
        threading.Thread(target=_read_lines, args=(proc.stdout, lines), daemon=True).start()
        address, seen, deadline = None, [], time.monotonic() + 60
        while address is None and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.5)
            except queue.Empty:
                continue
            if line is None:
                break
            seen.append(line)
            if line.startswith("listening on "):
                address = line[len("listening on "):].strip()
        if address is None:
            pytest.fail(f"blurr-server did not print 'listening on HOST:PORT'; stdout: {''.join(seen)!r}")
        # It listens before the model is loaded: wait (bounded) for SERVING.
        with PolicyClient(address, timeout=2.0) as probe:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if probe.server_info(refresh=True).serving_status == "SERVING":
                        break
                except PolicyError:
                    pass
                if time.monotonic() > deadline:
                    pytest.fail("blurr-server never reported SERVING")
                time.sleep(0.1)
        yield address
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture
def client(server):
    with PolicyClient(server, timeout=30.0) as c:
        yield c


def image(seed, h=224, w=224):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def state(client):
    n = client.server_info().state_dim
    return np.linspace(-0.3, 0.3, n, dtype=np.float32)


def test_full_episode(client):
    info = client.server_info()
    assert info.model.name == "pi0-tiny"
    episode = client.start_episode("put the carrot on the plate", noise_seed=3)
    assert episode.info.cameras[0] == info.cameras[0]
    results = [episode.act(image(1), state(client), capture_timestamp_ns=10 + i) for i in range(5)]
    for i, r in enumerate(results):
        assert r.actions.dtype == np.float32
        assert r.actions.shape == (episode.info.horizon, episode.info.action_dim)
        assert np.all(np.isfinite(r.actions)) and np.any(r.actions != 0)
        assert r.first_step_index == i and r.capture_timestamp_ns == 10 + i
        assert r.timing.engine_s > 0 and r.timing.total_s >= r.timing.engine_s
    assert not np.allclose(results[0].actions, results[1].actions)  # fresh noise per Act
    # The same noise seed replays the first chunk.
    replay = client.start_episode("put the carrot on the plate", noise_seed=3)
    np.testing.assert_allclose(replay.act(image(1), state(client)).actions, results[0].actions, rtol=1e-5, atol=1e-6)
    assert episode.end() == 5
    with pytest.raises(PolicyError) as e:
        episode.act(image(1), state(client))
    assert e.value.code == grpc.StatusCode.NOT_FOUND
    replay.end()


def test_devices_and_placement(client):
    devices = client.devices()
    assert [d.name for d in devices] == ["cpu:0", "cpu:1"]
    assert all(d.backend == "cpu" and d.memory_used_bytes > 0 for d in devices)
    assert client.server_info(refresh=True).device == "cpu:0, cpu:1"
    first = client.start_episode("open the drawer", episode_id="placement-a", noise_seed=1)
    second = client.start_episode("open the drawer", episode_id="placement-b", noise_seed=1)
    assert first.info.device in ("cpu:0", "cpu:1") and second.info.device in ("cpu:0", "cpu:1")
    by_name = {d.name: d for d in client.devices()}
    assert by_name[first.info.device].episodes_active >= 1 and by_name[second.info.device].episodes_active >= 1
    # The same seed gives the same chunk wherever the episodes run (one model source).
    np.testing.assert_allclose(first.act(image(4), state(client)).actions, second.act(image(4), state(client)).actions,
                               rtol=1e-5, atol=1e-6)
    # Replacing an episode keeps its device.
    again = client.start_episode("close the drawer", episode_id="placement-a", noise_seed=2)
    assert again.info.replaced and again.info.device == first.info.device
    again.end()
    second.end()


def test_batch_act(client):
    a = client.start_episode("stack the green block", noise_seed=1)
    b = client.start_episode("stack the green block", noise_seed=2)
    cam = a.info.cameras[0]
    s = state(client)
    results = client.batch_act([
        (a.id, {cam: image(5)}, s),
        (b.id, {cam: image(6)}, s),
        ("ep-never-started", {cam: image(5)}, s),
        (a.id, {"no_such_camera": image(5)}, s),
    ])
    assert results[0].episode_id == a.id and results[1].episode_id == b.id
    assert results[0].actions.shape == (a.info.horizon, a.info.action_dim)
    assert isinstance(results[2], PolicyError) and results[2].code == grpc.StatusCode.NOT_FOUND
    assert isinstance(results[3], PolicyError) and results[3].code == grpc.StatusCode.INVALID_ARGUMENT
    a.end()
    b.end()


def test_stream_act(client):
    episode = client.start_episode("put the spoon on the towel", noise_seed=4)
    s = state(client)
    with client.stream(episode.id) as stream:
        first = stream.act(image(2), s)
        with pytest.raises(PolicyError) as e:
            stream.act(image(2), np.full_like(s, np.nan))
        second = stream.act(image(2), s)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert (first.first_step_index, second.first_step_index) == (0, 1)
    assert episode.end() == 2


def test_bad_input_gets_the_right_code(client):
    episode = client.start_episode("put eggplant in basket")
    cam, s = episode.info.cameras[0], state(client)
    cases = [
        ("NaN state", dict(images={cam: image(1)}, state=np.full_like(s, np.nan)), grpc.StatusCode.INVALID_ARGUMENT),
        ("state too long", dict(images={cam: image(1)}, state=np.append(s, 1.0)), grpc.StatusCode.INVALID_ARGUMENT),
        ("unknown camera", dict(images={"wrist_9": image(1)}, state=s), grpc.StatusCode.INVALID_ARGUMENT),
        ("no image", dict(images={}, state=s), grpc.StatusCode.INVALID_ARGUMENT),
    ]
    for name, kwargs, code in cases:
        with pytest.raises(PolicyError) as e:
            client.act(episode.id, **kwargs)
        assert e.value.code == code, name
        assert e.value.message, name
    with pytest.raises(PolicyError) as e:
        client.act("ep-unknown-xyz", {cam: image(1)}, s)
    assert e.value.code == grpc.StatusCode.NOT_FOUND
    with pytest.raises(PolicyError) as e:
        client.start_episode("")
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(PolicyError) as e:
        client.start_episode("pick", options={"num_steps": 51})
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(PolicyError) as e:
        # 1 ns: spent before the call is sent, so the client refuses it itself. (With 1 us a fast
        # machine could send it with a sub-microsecond timeout, which gRPC rounds up to a
        # millisecond on the wire, and a fast Act could come back OK: the C++ test did, once.)
        client.act(episode.id, {cam: image(1)}, s, timeout=1e-9)
    assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    # The episode survived every refusal; the late call was never sent, so this is its first Act.
    assert episode.act(image(1), s).first_step_index == 0
    episode.end()


def test_simpler_env_policy_end_to_end(client):
    info = client.server_info()
    if info.action_dim < 7:
        pytest.skip(f"the server's model has {info.action_dim} action values; SimplerEnv needs 7")
    policy = SimplerEnvPolicy(client, "widowx_bridge", replan_every=3, noise_seed=0)
    env = fakes.FakeSimplerEnv(max_episode_steps=7)
    obs, _ = env.reset()
    policy.reset(env.get_language_instruction())
    truncated = False
    while not truncated:
        raw, action = policy.step(fakes.fake_get_image(env, obs), env.get_language_instruction(),
                                  eef_pos=obs["agent"]["eef_pos"])
        assert set(action) == {"world_vector", "rot_axangle", "gripper", "terminate_episode"}
        assert action["gripper"][0] in (-1.0, 1.0)
        obs, _, _, truncated, _ = env.step(np.concatenate([action["world_vector"], action["rot_axangle"],
                                                           action["gripper"]]))
    assert len(env.actions) == 7 and policy.broker.chunks_fetched == 3
    policy.close()


def test_maniskill_batch_policy_end_to_end(client):
    n = 3
    policy = ManiSkillBatchPolicy(client, n, replan_every=2, noise_seed=5)
    policy.reset("put the carrot on the plate")
    images = np.stack([image(10 + i, 64, 80) for i in range(n)])
    states = np.tile(state(client), (n, 1))
    chunks = policy.act(images, states)
    info = policy.infos[0]
    assert chunks.shape == (n, info.horizon, info.action_dim) and chunks.dtype == np.float32
    assert not np.allclose(chunks[0], chunks[1])  # different envs, different seeds and images
    # Lock-step envs are what batching is for: one BatchAct per chunk, its items queued together.
    # Each env's chunk is still its own: an env alone (same seed, same image) gives the same one.
    alone = ManiSkillBatchPolicy(client, 1, replan_every=2, noise_seed=5)
    alone.reset("put the carrot on the plate")
    solo = alone.act(images[:1], states[:1])
    np.testing.assert_allclose(chunks[0], solo[0], rtol=1e-4, atol=1e-5)
    alone.close()
    for t in range(3):
        assert policy.step(images, states).shape == (n, info.action_dim)
    policy.close()


def test_maniskill_batch_policy_with_more_envs_than_the_queue_holds(client):
    # 48 lock-step envs over two devices whose queues hold 16 each: every step's BatchAct is
    # admitted whole (on both devices at once), so no env is refused.
    n = 48
    policy = ManiSkillBatchPolicy(client, n, replan_every=1, noise_seed=11)
    policy.reset("stack the blocks")
    images = np.stack([image(i, 32, 32) for i in range(n)])
    states = np.tile(state(client), (n, 1))
    for t in range(2):
        actions = policy.step(images, states)
        assert actions.shape == (n, policy.infos[0].action_dim) and np.isfinite(actions).all()
    assert {info.device for info in policy.infos} == {"cpu:0", "cpu:1"}
    policy.close()
