"""SimplerEnvPolicy: a BLURR episode behind SimplerEnv's policy interface.

SimplerEnv (github.com/simpler-env/SimplerEnv) evaluates a policy object with two methods, the
interface its own policies (simpler_env/policies/{rt1,octo,openvla,openpi,...}) implement:

* ``reset(task_description)`` at the start of every episode;
* ``step(image, task_description, *args, **kwargs) -> (raw_action, action)``, where ``image`` is
  uint8 [H, W, 3] and ``action`` is the dict the evaluator sends to the ManiSkill2 env as
  ``np.concatenate([action["world_vector"], action["rot_axangle"], action["gripper"]])``:
  ``world_vector`` (3,) end-effector translation, ``rot_axangle`` (3,) rotation as an axis-angle
  vector, ``gripper`` (1,), ``terminate_episode`` (1,) (1 ends the episode; the evaluator stops on
  ``action["terminate_episode"][0] > 0``). ``raw_action`` is the model's output before processing;
  SimplerEnv's policies fill it with ``world_vector``, ``rotation_delta`` (roll, pitch, yaw) and
  ``open_gripper`` (range [0, 1]; 1 = open). A ``step`` whose task_description differs from the
  current one resets the policy state (SimplerEnv's long-horizon tasks change it mid-episode).
  The evaluators for pi0-style models pass the proprioception as ``eef_pos=obs["agent"]["eef_pos"]``
  (xyz, quaternion wxyz, gripper openness 0 = closed … 1 = open).

The conversions below follow SimplerEnv's policies (octo_model.py, openpi/pi0_or_fast.py,
lerobotpi/pi0_or_fast.py):

* the model's action row is [x, y, z, roll, pitch, yaw, gripper, ...] (the Bridge / Fractal
  layout): ``world_vector = row[0:3] * action_scale``;
* ``rot_axangle``: the Euler angles are converted with transforms3d's ``euler2axangle(roll, pitch,
  yaw)`` (axes "sxyz": static frame, R = Rz(yaw)·Ry(pitch)·Rx(roll)); the axis-angle vector is
  axis × angle × action_scale, with angle = 2·acos(w) of the rotation's quaternion (so in [0, 2π]);
* Bridge (WidowX, ``widowx_bridge``): ``gripper = +1`` (open) when ``open_gripper > 0.5``, else
  ``-1`` (close);
* Google Robot (``google_robot``): the env takes a *relative* gripper command (+1 close, −1 open),
  made "sticky": the relative action is ``reference − open_gripper``; once its magnitude exceeds
  0.5, that command is repeated for ``sticky_gripper_num_repeat`` steps (10 in SimplerEnv's pi0
  adapters, 15 in its Octo adapter). As in SimplerEnv's pi0 adapters, the reference is the
  ``open_gripper`` of the first step and of the step that last triggered a sticky command (its Octo
  adapter uses the previous step's value instead, which a smooth continuous gripper output may
  never trigger);
* ``terminate_episode`` is always 0: pi0 does not predict termination; episodes end when the env
  truncates them.

SimplerEnv's pi0 adapters run chunks of 5 and execute 4 actions of each (``exec_horizon=4``):
``replan_every`` defaults to 4 here.
"""

import math
import os
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from .chunk import ActionChunkBroker
from .client import Episode, PolicyClient, PolicyError, new_episode_id

POLICY_SETUPS = ("widowx_bridge", "google_robot")
_DEFAULT_STICKY_REPEAT = {"widowx_bridge": 1, "google_robot": 10}

# Bridge end-effector poses are expressed relative to a top-down pose rather than the robot base;
# this is that rotation (bridge_data_robot's widowx_controller, as quoted by SimplerEnv's pi0 adapters).
BRIDGE_DEFAULT_ROT = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


# ---- rotation conversions ------------------------------------------------------------------------


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of R = Rz(yaw)·Ry(pitch)·Rx(roll), as the product qz ⊗ qy ⊗ qx."""
    hr, hp, hy = 0.5 * roll, 0.5 * pitch, 0.5 * yaw
    qx = np.array([math.cos(hr), math.sin(hr), 0.0, 0.0])
    qy = np.array([math.cos(hp), 0.0, math.sin(hp), 0.0])
    qz = np.array([math.cos(hy), 0.0, 0.0, math.sin(hy)])
    return _quat_mul(_quat_mul(qz, qy), qx)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def euler_to_axis_angle(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """The rotation vector (axis × angle, float64 (3,)) of Euler angles in transforms3d's "sxyz"
    convention, matching ``ax, angle = euler2axangle(roll, pitch, yaw); ax * angle``. The identity
    gives zeros; non-finite input gives NaNs."""
    q = euler_to_quat(float(roll), float(pitch), float(yaw))
    if not np.all(np.isfinite(q)):
        return np.full(3, np.nan)
    q = q / np.linalg.norm(q)
    v = q[1:]
    s = float(np.linalg.norm(v))
    if s < 3 * np.finfo(np.float64).eps:
        return np.zeros(3)
    angle = 2.0 * math.acos(max(-1.0, min(1.0, float(q[0]))))
    return v / s * angle


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (need not be normalized)."""
    w, x, y, z = (float(c) for c in q)
    n = w * w + x * x + y * y + z * z
    if n < np.finfo(np.float64).eps:
        return np.eye(3)
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)],
        ]
    )


def matrix_to_euler(m) -> Tuple[float, float, float]:
    """(roll, pitch, yaw) with m = Rz(yaw)·Ry(pitch)·Rx(roll) (transforms3d's "sxyz" mat2euler)."""
    m = np.asarray(m, dtype=np.float64)
    cy = math.hypot(m[0, 0], m[1, 0])
    if cy > 4 * np.finfo(np.float64).eps:
        return math.atan2(m[2, 1], m[2, 2]), math.atan2(-m[2, 0], cy), math.atan2(m[1, 0], m[0, 0])
    return math.atan2(-m[1, 2], m[1, 1]), math.atan2(-m[2, 0], cy), 0.0  # gimbal lock: yaw folded into roll


def bridge_state_from_eef_pos(eef_pos) -> np.ndarray:
    """The 8-value Bridge proprioception pi0 Bridge models are trained on, from SimplerEnv's WidowX
    ``eef_pos`` (x, y, z, qw, qx, qy, qz, gripper openness): xyz, the roll/pitch/yaw of the pose
    in the top-down frame (R · BRIDGE_DEFAULT_ROTᵀ), a zero pad, the openness."""
    p = np.asarray(eef_pos, dtype=np.float64).ravel()
    if p.size != 8:
        raise ValueError(f"eef_pos must have 8 values (xyz, wxyz, gripper), got {p.size}")
    rpy = matrix_to_euler(quat_to_matrix(p[3:7]) @ BRIDGE_DEFAULT_ROT.T)
    return np.concatenate([p[:3], rpy, [0.0], p[7:8]]).astype(np.float32)


# ---- gripper conventions -------------------------------------------------------------------------


def bridge_gripper(open_gripper) -> np.ndarray:
    """WidowX gripper command: +1 (open) when the model's openness is > 0.5, else −1 (close)."""
    return 2.0 * (np.asarray(open_gripper, dtype=np.float64) > 0.5) - 1.0


class StickyGripper:
    """Google Robot relative gripper command (+1 close, −1 open, 0 hold), sticky for num_repeat steps."""

    def __init__(self, num_repeat: int):
        if num_repeat < 1:
            raise ValueError("num_repeat must be >= 1")
        self.num_repeat = int(num_repeat)
        self.reset()

    def reset(self) -> None:
        self.reference: Optional[float] = None  # openness the last command was relative to
        self.sticky_on = False
        self.sticky_action = 0.0
        self.repeats = 0

    def __call__(self, open_gripper: float) -> np.ndarray:
        current = float(np.asarray(open_gripper).ravel()[0])
        if self.reference is None:
            self.reference = current
            relative = 0.0
        else:
            relative = self.reference - current
        if abs(relative) > 0.5 and not self.sticky_on:
            self.sticky_on = True
            self.sticky_action = relative
            self.reference = current
        if self.sticky_on:
            self.repeats += 1
            relative = self.sticky_action
        if self.repeats == self.num_repeat:
            self.sticky_on = False
            self.repeats = 0
            self.sticky_action = 0.0
        return np.array([relative])


def process_action(
    row, policy_setup: str, *, action_scale: float = 1.0, sticky: Optional[StickyGripper] = None
) -> Tuple[Dict[str, np.ndarray], Dict[str, np.ndarray]]:
    """(raw_action, action) for one model action row, in SimplerEnv's formats."""
    row = np.asarray(row, dtype=np.float64).ravel()
    if row.size < 7:
        raise ValueError(f"an action row needs at least 7 values (xyz, rpy, gripper), got {row.size}")
    raw_action = {
        "world_vector": row[0:3].copy(),
        "rotation_delta": row[3:6].copy(),
        "open_gripper": row[6:7].copy(),  # [0, 1]; 1 = open
    }
    action = {
        "world_vector": raw_action["world_vector"] * action_scale,
        "rot_axangle": euler_to_axis_angle(*raw_action["rotation_delta"]) * action_scale,
    }
    if policy_setup == "widowx_bridge":
        action["gripper"] = bridge_gripper(raw_action["open_gripper"])
    elif policy_setup == "google_robot":
        if sticky is None:
            raise ValueError("google_robot needs a StickyGripper")
        action["gripper"] = sticky(raw_action["open_gripper"])
    else:
        raise ValueError(f"policy_setup must be one of {POLICY_SETUPS}, got {policy_setup!r}")
    action["terminate_episode"] = np.array([0.0])
    return raw_action, action


# ---- the policy ----------------------------------------------------------------------------------


def _default_state(info, *args, **kwargs):
    """eef_pos → Bridge proprioception when the model takes 8 state values; zeros otherwise."""
    eef_pos = kwargs.get("eef_pos")
    if eef_pos is not None and info.state_dim == 8:
        return bridge_state_from_eef_pos(eef_pos)
    return np.zeros(info.state_dim, dtype=np.float32)


class SimplerEnvPolicy:
    """A BLURR policy server behind SimplerEnv's ``reset`` / ``step`` interface (module docstring).

    client: a PolicyClient; policy_setup: "widowx_bridge" or "google_robot"; replan_every: actions
    executed per chunk; camera: the server camera the image goes to (default: its first);
    state_fn(info, *step_args, **step_kwargs) → state vector (default: Bridge proprioception from
    ``eef_pos`` for 8-dim states, else zeros); options / noise_seed: the episode's inference options
    and noise seed (reproducible runs); timeout: per Act, seconds.
    """

    def __init__(
        self,
        client: PolicyClient,
        policy_setup: str = "widowx_bridge",
        *,
        replan_every: int = 4,
        action_scale: float = 1.0,
        sticky_gripper_num_repeat: Optional[int] = None,
        camera: Optional[str] = None,
        state_fn: Optional[Callable[..., Any]] = None,
        options=None,
        noise_seed: Optional[int] = None,
        timeout: Optional[float] = None,
    ):
        if policy_setup not in POLICY_SETUPS:
            raise ValueError(f"policy_setup must be one of {POLICY_SETUPS}, got {policy_setup!r}")
        self.client = client
        self.policy_setup = policy_setup
        self.action_scale = float(action_scale)
        self.camera = camera
        self.state_fn = state_fn or _default_state
        self.options = options
        self.noise_seed = noise_seed
        self.timeout = timeout
        self.broker = ActionChunkBroker(replan_every)
        repeat = sticky_gripper_num_repeat or _DEFAULT_STICKY_REPEAT[policy_setup]
        self.sticky = StickyGripper(repeat)
        self.task_description: Optional[str] = None
        self.episode: Optional[Episode] = None
        self._episode_id: Optional[str] = None

    def reset(self, task_description: str) -> None:
        """A new episode for a new env episode (the previous one is ended on the server)."""
        self._end_episode()
        self._episode_id = new_episode_id("simpler")
        self._start(task_description)

    def _start(self, task_description: str) -> None:
        # StartEpisode on an existing ID replaces that episode (how a changed instruction is handled).
        self.episode = self.client.start_episode(
            task_description,
            episode_id=self._episode_id,
            options=self.options,
            noise_seed=self.noise_seed,
            timeout=self.timeout,
        )
        info = self.episode.info
        if info.action_dim < 7:
            raise ValueError(
                f"the server's model has {info.action_dim} action values per step; SimplerEnv needs "
                "at least 7 (xyz, roll/pitch/yaw, gripper)"
            )
        if self.camera is not None and self.camera not in info.cameras:
            raise ValueError(f"camera {self.camera!r} is not one of the model's {list(info.cameras)}")
        self.task_description = task_description
        self.broker.reset()
        self.sticky.reset()

    def step(self, image: np.ndarray, task_description: Optional[str] = None, *args, **kwargs):
        """(raw_action, action) for this control step; see the module docstring."""
        if self.episode is None:
            self.reset(task_description if task_description is not None else "")
        elif task_description is not None and task_description != self.task_description:
            self._start(task_description)
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"SimplerEnv images are uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
        info = self.episode.info

        def fetch():
            state = self.state_fn(info, *args, **kwargs)
            camera = self.camera or info.cameras[0]
            return self.client.act(info.episode_id, {camera: image}, state, timeout=self.timeout).actions

        row = self.broker.next(fetch)
        return process_action(row, self.policy_setup, action_scale=self.action_scale, sticky=self.sticky)

    def visualize_epoch(self, predicted_raw_actions, images, save_path: str) -> None:
        """SimplerEnv's evaluator calls this after an episode; we save the raw actions as .npz
        (no plotting dependency) next to where it asked for a figure."""
        keys = ("world_vector", "rotation_delta", "open_gripper")
        arrays = {k: np.array([a[k] for a in predicted_raw_actions]) for k in keys} if predicted_raw_actions else {}
        directory = os.path.dirname(save_path)
        if directory:
            os.makedirs(directory, exist_ok=True)
        np.savez(os.path.splitext(save_path)[0] + ".npz", **arrays)

    def close(self) -> None:
        self._end_episode()

    def _end_episode(self) -> None:
        if self.episode is None:
            return
        try:
            self.episode.end(timeout=self.timeout)
        except PolicyError:
            pass  # already evicted or expired: nothing to free
        self.episode = None
