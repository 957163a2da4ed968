"""blurr_client: the Python client of the BLURR policy server (blurr.v1.PolicyService).

* ``PolicyClient`` — numpy in (uint8 [H, W, 3] images, float state), numpy out (float32 [H, A]
  action chunks); deadlines on every call; retries on UNAVAILABLE; TLS and bearer tokens.
* ``ActionChunkBroker`` — one action per control step, a new chunk every k steps.
* ``SimplerEnvPolicy`` — SimplerEnv's ``reset`` / ``step`` policy interface (Bridge / Google Robot).
* ``ManiSkillBatchPolicy`` — N lock-step ManiSkill3 envs over one BatchAct per chunk.

The generated gRPC modules are found through ``BLURR_PYTHON_GEN_DIR``, ``BLURR_BUILD_DIR/python``
or ``<repo>/build/python`` (see ``_proto.py``). Works with Debian's /usr/bin/python3 and
python3-grpcio / python3-protobuf / python3-numpy.
"""

from ._proto import pb2
from .chunk import ActionChunkBroker
from .client import (
    EPISODE_ID_METADATA_KEY,
    ActResult,
    ActStream,
    DeviceInfo,
    Episode,
    EpisodeInfo,
    PolicyClient,
    PolicyError,
    RetryPolicy,
    Timing,
    inference_options,
    new_episode_id,
)
from .maniskill import ManiSkillBatchPolicy, to_bridge_env_actions
from .simpler_env import (
    SimplerEnvPolicy,
    StickyGripper,
    bridge_gripper,
    bridge_state_from_eef_pos,
    euler_to_axis_angle,
    process_action,
)

__all__ = [
    "EPISODE_ID_METADATA_KEY",
    "ActResult",
    "ActStream",
    "ActionChunkBroker",
    "DeviceInfo",
    "Episode",
    "EpisodeInfo",
    "ManiSkillBatchPolicy",
    "PolicyClient",
    "PolicyError",
    "RetryPolicy",
    "SimplerEnvPolicy",
    "StickyGripper",
    "Timing",
    "bridge_gripper",
    "bridge_state_from_eef_pos",
    "euler_to_axis_angle",
    "inference_options",
    "new_episode_id",
    "pb2",
    "process_action",
    "to_bridge_env_actions",
]
