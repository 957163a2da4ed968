"""ActionChunkBroker (no server needed)."""

import numpy as np
import pytest

from blurr_client import ActionChunkBroker


def make_chunk(tag, horizon=6, dim=3):
    # Row r of chunk `tag` holds tag*100 + r in every column: easy to tell apart.
    return np.repeat((tag * 100 + np.arange(horizon, dtype=np.float32))[:, None], dim, axis=1)


def test_fetches_every_k_steps_and_serves_rows_in_order():
    broker = ActionChunkBroker(replan_every=4)
    fetched = []

    def fetch():
        fetched.append(len(fetched))
        return make_chunk(len(fetched))

    got = [broker.next(fetch)[0] for _ in range(10)]
    # chunk 1 rows 0..3, chunk 2 rows 0..3, chunk 3 rows 0..1
    assert got == [100, 101, 102, 103, 200, 201, 202, 203, 300, 301]
    assert broker.chunks_fetched == 3 and len(fetched) == 3
    assert broker.index == 2


def test_reset_forces_a_fetch():
    broker = ActionChunkBroker(replan_every=3)
    calls = []
    broker.next(lambda: calls.append(1) or make_chunk(1))
    broker.reset()
    assert broker.chunk is None
    assert broker.next(lambda: calls.append(2) or make_chunk(2))[0] == 200
    assert calls == [1, 2]


def test_returns_copies_and_float32():
    broker = ActionChunkBroker(replan_every=2)
    a = broker.next(lambda: make_chunk(1).astype(np.float64))
    assert a.dtype == np.float32
    a[:] = -1
    assert broker.chunk[0, 0] == 100  # the served action is a copy


def test_rejects_bad_chunks_and_settings():
    with pytest.raises(ValueError):
        ActionChunkBroker(replan_every=0)
    broker = ActionChunkBroker(replan_every=5)
    with pytest.raises(ValueError, match="rows"):
        broker.next(lambda: make_chunk(1, horizon=4))
    with pytest.raises(ValueError):
        broker.set_chunk(np.zeros(5, dtype=np.float32))
    with pytest.raises(RuntimeError):
        ActionChunkBroker(replan_every=1).pop()


def test_replan_every_horizon_uses_every_row():
    broker = ActionChunkBroker(replan_every=6)
    got = [broker.next(lambda: make_chunk(broker.chunks_fetched + 1))[0] for _ in range(12)]
    assert got == [100, 101, 102, 103, 104, 105, 200, 201, 202, 203, 204, 205]
