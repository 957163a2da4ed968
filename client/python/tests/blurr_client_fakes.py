"""Test support for blurr_client: fakes for the adapter tests (a policy client that needs no
server, an environment that follows SimplerEnv's ManiSkill2-real2sim conventions) and where the
build is. (A distinct module name, so it never collides with other test directories' helpers.)"""

import os

import grpc
import numpy as np

from blurr_client import ActResult, Episode, EpisodeInfo, PolicyError, Timing

REPO_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))


def build_dir() -> str:
    """$BLURR_BUILD_DIR, default <repo>/build."""
    return os.environ.get("BLURR_BUILD_DIR") or os.path.join(REPO_ROOT, "build")


CAMERAS = ("base_0_rgb", "left_wrist_0_rgb")
HORIZON = 5
ACTION_DIM = 7
STATE_DIM = 8


def fake_chunk(episode_index: int, act_index: int) -> np.ndarray:
    """Chunk `act_index` of episode `episode_index`, with hand-checkable rows:
    world_vector = [0.01·(act+1), 0.001·row, −0.002 − episode/1000], rpy = [0.1·row, 0, 0]
    (so rot_axangle = [0.1·row, 0, 0]), openness 0.9 (open) on even Acts and 0.1 (close) on odd."""
    rows = []
    for r in range(HORIZON):
        openness = 0.9 if act_index % 2 == 0 else 0.1
        rows.append([0.01 * (act_index + 1), 0.001 * r, -0.002 - episode_index / 1000, 0.1 * r, 0.0, 0.0, openness])
    return np.array(rows, dtype=np.float32)


def _timing():
    return Timing(0, 0, 0, 0, 0, 0, 0.001, 0.0008, 0.5, 1)


class FakePolicyClient:
    """Duck-types the PolicyClient calls the adapters make, and records them."""

    def __init__(self, state_dim=STATE_DIM, action_dim=ACTION_DIM):
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.calls = []  # ("start", id, instruction) / ("act", id, {camera: image}, state) / ("end", id) / ("batch", n)
        self.episodes = {}  # id → [episode index, acts]
        self.evict_once = set()  # episode IDs whose next Act answers NOT_FOUND once
        self.fail_items = {}  # episode ID → (code, message) for BatchAct items

    def _info(self, episode_id, replaced):
        return EpisodeInfo(
            episode_id=episode_id,
            cameras=CAMERAS,
            image_width=32,
            image_height=32,
            resize_method="resize_with_pad_bilinear_centered",
            state_dim=self.state_dim,
            action_dim=self.action_dim,
            horizon=HORIZON,
            model_action_dim=8,
            model_name="fake",
            model_identity="fake",
            noise_seed=0,
            instruction_tokens=3,
            instruction_truncated=False,
            replaced=replaced,
            proto=None,
        )

    def start_episode(self, instruction, *, episode_id=None, options=None, noise_seed=None, timeout=None):
        self.calls.append(("start", episode_id, instruction))
        replaced = episode_id in self.episodes
        self.episodes[episode_id] = [len(self.episodes) if not replaced else self.episodes[episode_id][0], 0]
        return Episode(self, self._info(episode_id, replaced), instruction)

    def _act(self, episode_id):
        if episode_id in self.evict_once:
            self.evict_once.discard(episode_id)
            self.episodes.pop(episode_id, None)
            raise PolicyError(grpc.StatusCode.NOT_FOUND, f"episode {episode_id} was evicted")
        if episode_id not in self.episodes:
            raise PolicyError(grpc.StatusCode.NOT_FOUND, f"unknown episode {episode_id}")
        if episode_id in self.fail_items:
            raise PolicyError(*self.fail_items[episode_id])
        ep = self.episodes[episode_id]
        chunk = fake_chunk(ep[0], ep[1])[:, : self.action_dim]
        ep[1] += 1
        return ActResult(episode_id, chunk, ep[1] - 1, 0, _timing())

    def act(self, episode_id, images, state=None, *, timeout=None, **kwargs):
        self.calls.append(("act", episode_id, dict(images), None if state is None else np.asarray(state)))
        return self._act(episode_id)

    def act_request(self, episode_id, images, state=None, **kwargs):
        return (episode_id, dict(images), None if state is None else np.asarray(state))

    def batch_act(self, requests, timeout=None):
        self.calls.append(("batch", len(requests)))
        out = []
        for episode_id, images, state in requests:
            self.calls.append(("act", episode_id, images, state))
            try:
                out.append(self._act(episode_id))
            except PolicyError as e:
                out.append(e)
        return out

    def end_episode(self, episode_id, timeout=None):
        self.calls.append(("end", episode_id))
        if self.episodes.pop(episode_id, None) is None:
            raise PolicyError(grpc.StatusCode.NOT_FOUND, f"unknown episode {episode_id}")
        return 0

    def of(self, kind):
        return [c for c in self.calls if c[0] == kind]


class FakeSimplerEnv:
    """A SimplerEnv prepackaged task as its evaluators drive it (simpler_env.make(name)):
    reset() → (obs, info); get_language_instruction(); is_final_subtask(); advance_to_next_subtask();
    step(7-vector [world_vector, rot_axangle, gripper]) → (obs, reward, terminated, truncated, info),
    truncating after max_episode_steps. obs["image"][camera]["rgb"] is uint8 [H, W, 3] (pixel
    value = the step number, so tests can tell which frame was sent); obs["agent"]["eef_pos"] is
    (x, y, z, qw, qx, qy, qz, gripper openness)."""

    def __init__(self, max_episode_steps=10, instructions=("put carrot on plate",), switch_at=None, success_at=None):
        self.max_episode_steps = max_episode_steps
        self.instructions = instructions
        self.switch_at = switch_at
        self.success_at = success_at
        self.actions = []

    def _obs(self):
        c = np.sqrt(0.5)
        return {
            "image": {"3rd_view_camera": {"rgb": np.full((24, 32, 3), self.t % 256, dtype=np.uint8)}},
            "agent": {"eef_pos": np.array([0.1 * self.t, 0.2, 0.3, c, 0.0, c, 0.0, 1.0])},
        }

    def reset(self, seed=None, options=None):
        self.t = 0
        self.subtask = 0
        self.actions = []
        return self._obs(), {}

    def get_language_instruction(self):
        return self.instructions[self.subtask]

    def is_final_subtask(self):
        return self.subtask == len(self.instructions) - 1

    def advance_to_next_subtask(self):
        self.subtask = min(self.subtask + 1, len(self.instructions) - 1)

    def step(self, action):
        action = np.asarray(action)
        assert action.shape == (7,), action.shape
        self.actions.append(action.copy())
        self.t += 1
        if self.switch_at is not None and self.t == self.switch_at:
            self.advance_to_next_subtask()
        terminated = self.success_at is not None and self.t >= self.success_at
        truncated = self.t >= self.max_episode_steps
        return self._obs(), 0.0, terminated, truncated, {"success": terminated}


def fake_get_image(env, obs, camera_name=None):
    """SimplerEnv's get_image_from_maniskill2_obs_dict for the fake env."""
    return obs["image"][camera_name or "3rd_view_camera"]["rgb"]
