"""An action-chunk broker: one action per control step, a new chunk every k steps.

A pi0 Act returns a chunk of ``horizon`` future actions. A controller executes the first ``k`` of
them open loop, then asks for a fresh chunk from the newest observation (SimplerEnv's pi0 adapters
execute 4 actions of each chunk; a real robot at 50 Hz may execute 10–25). ``ActionChunkBroker``
keeps that bookkeeping in one place::

    broker = ActionChunkBroker(replan_every=4)
    for t in range(steps):
        action = broker.next(lambda: episode.act(image, state).actions)   # [A] float32

The fetch callable is called only on the steps that need a new chunk, so the observation is sent
only then.
"""

from typing import Callable, Optional

import numpy as np


class ActionChunkBroker:
    """Serves actions from the current chunk; fetches a new chunk every ``replan_every`` steps."""

    def __init__(self, replan_every: int):
        if int(replan_every) < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        self.replan_every = int(replan_every)
        self.reset()

    def reset(self) -> None:
        """Forgets the current chunk: the next ``next`` call fetches."""
        self._chunk: Optional[np.ndarray] = None
        self._index = 0
        self.chunks_fetched = 0

    @property
    def chunk(self) -> Optional[np.ndarray]:
        """The current chunk [H, A] (None before the first fetch)."""
        return self._chunk

    @property
    def index(self) -> int:
        """The row of the current chunk that the next ``next`` call serves (when it does not fetch)."""
        return self._index

    def needs_chunk(self) -> bool:
        return self._chunk is None or self._index >= self.replan_every

    def set_chunk(self, chunk) -> None:
        """Installs a chunk fetched elsewhere (e.g. a batched call); serving restarts at its row 0."""
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim != 2 or chunk.shape[0] < 1:
            raise ValueError(f"an action chunk must be [H, A] with H >= 1, got shape {chunk.shape}")
        if chunk.shape[0] < self.replan_every:
            raise ValueError(
                f"the chunk has {chunk.shape[0]} rows but replan_every is {self.replan_every}: "
                "ask for a new chunk at least every horizon steps"
            )
        self._chunk = chunk
        self._index = 0
        self.chunks_fetched += 1

    def pop(self) -> np.ndarray:
        """The next action of the current chunk, without fetching."""
        if self._chunk is None or self._index >= self._chunk.shape[0]:
            raise RuntimeError("no action left in the current chunk: call set_chunk or next")
        action = self._chunk[self._index].copy()
        self._index += 1
        return action

    def next(self, fetch: Callable[[], np.ndarray]) -> np.ndarray:
        """The action for this step [A]; calls ``fetch()`` → [H, A] first when a new chunk is due."""
        if self.needs_chunk():
            self.set_chunk(fetch())
        return self.pop()
