"""ManiSkillBatchPolicy against a fake client (no server needed)."""

import grpc
import numpy as np
import pytest

import blurr_client_fakes as fakes
from blurr_client import ManiSkillBatchPolicy, PolicyError


class FakeTensor:
    """Just enough of a torch tensor on a GPU: .detach().cpu().numpy()."""

    def __init__(self, a):
        self.a = a

    def detach(self):
        return self

    def cpu(self):
        return self

    def numpy(self):
        return self.a


def batch_images(n, t):
    # env i at step t: pixel value 10·i + t
    return np.stack([np.full((16, 20, 3), 10 * i + t, dtype=np.uint8) for i in range(n)])


def test_batched_chunks_one_batch_act_per_k_steps():
    n = 3
    client = fakes.FakePolicyClient()
    policy = ManiSkillBatchPolicy(client, n, replan_every=3)
    policy.reset(["put carrot on plate"] * n)
    starts = client.of("start")
    assert len(starts) == n and len({s[1] for s in starts}) == n  # one episode per env

    chunks = policy.act(FakeTensor(batch_images(n, 0)), np.ones((n, fakes.STATE_DIM)))
    assert chunks.shape == (n, fakes.HORIZON, fakes.ACTION_DIM) and chunks.dtype == np.float32
    for i in range(n):
        np.testing.assert_allclose(chunks[i], fakes.fake_chunk(i, 0))
    policy.reset("put carrot on plate")  # replaces the episodes (same IDs), fresh schedule
    assert [s[1] for s in client.of("start")[n:]] == [s[1] for s in starts]

    client.calls.clear()
    for t in range(7):
        actions = policy.step(batch_images(n, t))
        assert actions.shape == (n, fakes.ACTION_DIM)
        chunk_index, row = t // 3, t % 3
        for i in range(n):
            np.testing.assert_allclose(actions[i], fakes.fake_chunk(i, chunk_index)[row])
    assert len(client.of("batch")) == 3  # steps 0, 3, 6
    # Each item went to its own env's episode with that env's image, and zero states by default.
    acts = client.of("act")
    assert [a[1] for a in acts[:n]] == [s[1] for s in starts]
    for i, (_, _, images, state) in enumerate(acts[:n]):
        assert images["base_0_rgb"][0, 0, 0] == 10 * i
        np.testing.assert_array_equal(state, np.zeros(fakes.STATE_DIM, dtype=np.float32))
    policy.close()
    assert client.episodes == {}


def test_evicted_episode_is_restarted_and_retried():
    client = fakes.FakePolicyClient()
    policy = ManiSkillBatchPolicy(client, 2)
    policy.reset("task")
    client.evict_once.add(policy.episode_ids[1])
    chunks = policy.act(batch_images(2, 0))
    assert chunks.shape[0] == 2
    assert len(client.of("batch")) == 2  # the batch, then the retry of env 1 alone
    assert client.of("start")[-1][1] == policy.episode_ids[1]


def test_failed_item_names_the_env():
    client = fakes.FakePolicyClient()
    policy = ManiSkillBatchPolicy(client, 3)
    policy.reset("task")
    client.fail_items[policy.episode_ids[2]] = (grpc.StatusCode.INVALID_ARGUMENT, "state has 3 values, want 8")
    with pytest.raises(PolicyError) as e:
        policy.act(batch_images(3, 0))
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "env 2" in e.value.message and "want 8" in e.value.message


def test_changed_instruction_restarts_only_that_env():
    client = fakes.FakePolicyClient()
    policy = ManiSkillBatchPolicy(client, 2, replan_every=4)
    policy.reset(["a", "b"])
    policy.step(batch_images(2, 0))
    client.calls.clear()
    policy.step(batch_images(2, 1), instructions=["a", "b2"])
    assert client.of("start") == [("start", policy.episode_ids[1], "b2")]
    assert len(client.of("batch")) == 1  # replanned at once


def test_rejects_bad_batches():
    client = fakes.FakePolicyClient()
    policy = ManiSkillBatchPolicy(client, 2)
    with pytest.raises(RuntimeError):
        policy.act(batch_images(2, 0))
    policy.reset("task")
    with pytest.raises(ValueError):
        policy.act(batch_images(3, 0))
    with pytest.raises(ValueError):
        policy.act(batch_images(2, 0).astype(np.float32))
    with pytest.raises(ValueError):
        policy.reset(["only one"])
