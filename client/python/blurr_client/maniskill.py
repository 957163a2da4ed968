"""ManiSkillBatchPolicy: N lock-step ManiSkill3 environments served by one BatchAct per chunk.

ManiSkill3 runs N environments in one process (GPU simulation) and hands the policy batched
observations: images [N, H, W, 3] uint8 (torch tensors on the simulation device, or numpy), one
instruction per env (``env.unwrapped.get_language_instruction()``), and takes actions [N, D]. Its
SimplerEnv digital twins (PutCarrotOnPlateInScene-v1, ...) reset and truncate all envs together,
so one chunk schedule serves the whole batch::

    policy = ManiSkillBatchPolicy(client, num_envs=N, replan_every=4)
    policy.reset(instructions)                       # N episodes on the server
    while not done:
        actions = policy.step(images, states)        # [N, A] float32, one row per env
        obs, reward, terminated, truncated, info = env.step(to_bridge_env_actions(actions))

``act`` is the raw call: one BatchAct → chunks [N, H, A]. Any item that fails raises PolicyError
naming the env; an evicted episode (NOT_FOUND) is started again and its item retried once.
"""

from typing import List, Optional, Sequence, Union

import grpc
import numpy as np

from .chunk import ActionChunkBroker
from .client import PolicyClient, PolicyError, new_episode_id
from .simpler_env import euler_to_axis_angle


def to_numpy(x) -> np.ndarray:
    """numpy view of a numpy array or a (CPU or GPU) torch tensor, without importing torch."""
    if hasattr(x, "detach"):
        x = x.detach()
    if hasattr(x, "cpu"):
        x = x.cpu()
    if hasattr(x, "numpy"):
        x = x.numpy()
    return np.asarray(x)


def to_bridge_env_actions(actions) -> np.ndarray:
    """[N, >=7] model rows (xyz, roll/pitch/yaw, openness) → [N, 7] ManiSkill3 Bridge env actions:
    world_vector, rot_axangle (transforms3d "sxyz" euler → axis-angle), gripper binarized to +1 open /
    −1 close (the same conventions as SimplerEnvPolicy's widowx_bridge)."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 7:
        raise ValueError(f"actions must be [N, >=7], got shape {list(a.shape)}")
    out = np.empty((a.shape[0], 7), dtype=np.float32)
    out[:, 0:3] = a[:, 0:3]
    for i in range(a.shape[0]):
        out[i, 3:6] = euler_to_axis_angle(*a[i, 3:6])
    out[:, 6] = np.where(a[:, 6] > 0.5, 1.0, -1.0)
    return out


class ManiSkillBatchPolicy:
    """N server episodes, one per env; see the module docstring."""

    def __init__(
        self,
        client: PolicyClient,
        num_envs: int,
        *,
        replan_every: int = 4,
        camera: Optional[str] = None,
        options=None,
        noise_seed: Optional[int] = None,
        timeout: Optional[float] = None,
        episode_prefix: str = "ms3",
    ):
        if int(num_envs) < 1:
            raise ValueError("num_envs must be >= 1")
        self.client = client
        self.num_envs = int(num_envs)
        self.camera = camera
        self.options = options
        self.noise_seed = noise_seed
        self.timeout = timeout
        self.broker = ActionChunkBroker(replan_every)
        prefix = new_episode_id(episode_prefix)
        self.episode_ids = [f"{prefix}-env{i}" for i in range(self.num_envs)]
        self.instructions: List[Optional[str]] = [None] * self.num_envs
        self.infos = [None] * self.num_envs
        self._chunks: Optional[np.ndarray] = None  # [N, H, A]

    def _instructions(self, instructions: Union[str, Sequence[str]]) -> List[str]:
        if isinstance(instructions, str):
            return [instructions] * self.num_envs
        instructions = [str(s) for s in instructions]
        if len(instructions) != self.num_envs:
            raise ValueError(f"{len(instructions)} instructions for {self.num_envs} envs")
        return instructions

    def _start(self, i: int, instruction: str) -> None:
        seed = None if self.noise_seed is None else int(self.noise_seed) + i
        episode = self.client.start_episode(
            instruction, episode_id=self.episode_ids[i], options=self.options, noise_seed=seed, timeout=self.timeout
        )
        self.infos[i] = episode.info
        self.instructions[i] = instruction

    def reset(self, instructions: Union[str, Sequence[str]]) -> None:
        """Starts (or replaces) the N episodes; the next step fetches fresh chunks."""
        for i, instruction in enumerate(self._instructions(instructions)):
            self._start(i, instruction)
        self.broker.reset()

    def act(self, images, states=None) -> np.ndarray:
        """One BatchAct: images [N, H, W, 3] uint8, states [N, S] (default zeros) → chunks [N, H, A]."""
        if self.infos[0] is None:
            raise RuntimeError("call reset(instructions) first")
        images = to_numpy(images)
        if images.ndim != 4 or images.shape[0] != self.num_envs or images.shape[3] != 3 or images.dtype != np.uint8:
            raise ValueError(f"images must be uint8 [{self.num_envs}, H, W, 3], got {images.dtype} {list(images.shape)}")
        if states is None:
            states = np.zeros((self.num_envs, self.infos[0].state_dim), dtype=np.float32)
        states = to_numpy(states).astype(np.float32, copy=False).reshape(self.num_envs, -1)
        camera = self.camera or self.infos[0].cameras[0]
        requests = [
            self.client.act_request(self.episode_ids[i], {camera: images[i]}, states[i]) for i in range(self.num_envs)
        ]
        results = self.client.batch_act(requests, timeout=self.timeout)
        evicted = [i for i, r in enumerate(results) if isinstance(r, PolicyError) and r.code == grpc.StatusCode.NOT_FOUND]
        if evicted:
            for i in evicted:
                self._start(i, self.instructions[i])
            retried = self.client.batch_act([requests[i] for i in evicted], timeout=self.timeout)
            for i, r in zip(evicted, retried):
                results[i] = r
        for i, r in enumerate(results):
            if isinstance(r, PolicyError):
                raise PolicyError(r.code, f"env {i} (episode {self.episode_ids[i]}): {r.message}")
        return np.stack([r.actions for r in results])

    def step(self, images, states=None, instructions: Union[None, str, Sequence[str]] = None) -> np.ndarray:
        """Actions for this control step [N, A]. A changed instruction restarts that env's episode
        (and makes the whole batch fetch a new chunk now)."""
        if instructions is not None:
            new = self._instructions(instructions)
            changed = [i for i, s in enumerate(new) if s != self.instructions[i]]
            for i in changed:
                self._start(i, new[i])
            if changed:
                self.broker.reset()
        if self.broker.needs_chunk():
            self._chunks = self.act(images, states)
            # The broker tracks the row; the chunks themselves stay batched here.
            self.broker.set_chunk(self._chunks[0])
        row = self.broker.index
        self.broker.pop()
        return self._chunks[:, row, :].copy()

    def close(self) -> None:
        for i, episode_id in enumerate(self.episode_ids):
            if self.infos[i] is None:
                continue
            try:
                self.client.end_episode(episode_id, timeout=self.timeout)
            except PolicyError:
                pass
            self.infos[i] = None
