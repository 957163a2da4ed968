"""PolicyClient: the Python client of blurr.v1.PolicyService, numpy in and numpy out.

    from blurr_client import PolicyClient
    with PolicyClient("127.0.0.1:50051") as client:
        episode = client.start_episode("put the spoon on the towel")
        result = episode.act(image)              # image: uint8 [H, W, 3] for the first camera
        result.actions                           # float32 [horizon, action_dim], robot units
        episode.end()

Contract (the same as the C++ blurr::PolicyClient):
  * Every call has a deadline: its ``timeout`` argument, else the client's ``timeout``. The deadline
    bounds the whole call, retries and back-off sleeps included.
  * UNAVAILABLE (server loading, warming, draining; no connection yet) is retried with exponential
    back-off and jitter, at most ``RetryPolicy.max_attempts`` attempts in all; no other code is.
  * Episode calls send ``x-episode-id`` metadata (proxies route an episode to one replica by it);
    ``authorization: Bearer <token>`` is sent when a token is given.
  * A failed call raises ``PolicyError`` with the gRPC status code and the server's message. Bad
    arguments that the client can see itself (an image that is not uint8 [H, W, 3]) raise
    ValueError before anything is sent.
  * A client may be shared by threads (gRPC channels are thread-safe); a stream is used by one
    thread at a time.
"""

import dataclasses
import queue
import random
import threading
import time
import uuid
from typing import Any, List, Mapping, Optional, Sequence, Union

import grpc
import numpy as np

from ._proto import pb2, pb2_grpc

EPISODE_ID_METADATA_KEY = "x-episode-id"

_CODE_BY_NUMBER = {c.value[0]: c for c in grpc.StatusCode}


class PolicyError(Exception):
    """A failed call: ``code`` is a grpc.StatusCode, ``message`` the server's (or gRPC's) text."""

    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message

    @classmethod
    def from_rpc_error(cls, error: grpc.RpcError) -> "PolicyError":
        return cls(error.code(), error.details() or "")

    @classmethod
    def from_code_number(cls, code: int, message: str) -> "PolicyError":
        return cls(_CODE_BY_NUMBER.get(int(code), grpc.StatusCode.UNKNOWN), message)


@dataclasses.dataclass(frozen=True)
class RetryPolicy:
    max_attempts: int = 4  # attempts in all, the first included (1 = no retry)
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2  # each sleep is drawn uniformly from backoff × [1 − jitter, 1 + jitter]

    def backoff_s(self, retry: int, u: float) -> float:
        """The sleep before retry number ``retry`` (1 = the first), for u in [0, 1)."""
        base = min(self.initial_backoff_s * self.multiplier ** (retry - 1), self.max_backoff_s)
        return base * (1.0 + self.jitter * (2.0 * u - 1.0))


@dataclasses.dataclass(frozen=True)
class Timing:
    """ActResponse.timing, in seconds (engine_s: the engine's own time of the Act)."""

    queue_s: float
    preprocess_s: float
    vision_s: float
    prefix_s: float
    denoise_s: float
    postprocess_s: float
    total_s: float
    engine_s: float
    gflop: float
    batch_size: int

    @classmethod
    def from_proto(cls, t) -> "Timing":
        return cls(**{f.name: getattr(t, f.name) for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True)
class ActResult:
    episode_id: str
    actions: np.ndarray  # float32 [horizon, action_dim]
    first_step_index: int
    capture_timestamp_ns: int
    timing: Timing

    @classmethod
    def from_proto(cls, r) -> "ActResult":
        actions = np.array(r.actions, dtype=np.float32)
        if actions.size != r.horizon * r.action_dim:
            raise PolicyError(
                grpc.StatusCode.INTERNAL,
                f"the server sent {actions.size} action values for a {r.horizon} x {r.action_dim} chunk",
            )
        return cls(
            episode_id=r.episode_id,
            actions=actions.reshape(r.horizon, r.action_dim),
            first_step_index=r.first_step_index,
            capture_timestamp_ns=r.capture_timestamp_ns,
            timing=Timing.from_proto(r.timing),
        )


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """What StartEpisode returned: the geometry the client must match."""

    episode_id: str
    cameras: tuple
    image_width: int
    image_height: int
    resize_method: str
    state_dim: int
    action_dim: int
    horizon: int
    model_action_dim: int
    model_name: str
    model_identity: str
    noise_seed: int
    instruction_tokens: int
    instruction_truncated: bool
    replaced: bool
    proto: Any = dataclasses.field(repr=False, compare=False)
    device: str = ""  # the server device the episode was placed on ("cuda:1", "cpu:0"); it stays there

    @classmethod
    def from_proto(cls, r) -> "EpisodeInfo":
        return cls(
            episode_id=r.episode_id,
            cameras=tuple(r.cameras),
            image_width=r.image_width,
            image_height=r.image_height,
            resize_method=r.resize_method,
            state_dim=r.state_dim,
            action_dim=r.action_dim,
            horizon=r.horizon,
            model_action_dim=r.model_action_dim,
            model_name=r.model.name,
            model_identity=r.model.identity,
            noise_seed=r.noise_seed,
            instruction_tokens=r.instruction_tokens,
            instruction_truncated=r.instruction_truncated,
            replaced=r.replaced,
            device=r.device,
            proto=r,
        )


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    """One device of the server (GetServerInfoResponse.devices): its engine's load and memory.

    The server places a new episode on the device with the least ``queue_depth + running``, then
    the fewest ``episode_cache_bytes``, then the first listed."""

    name: str  # "cuda:0", "cpu:1" (the `device` label of the server's metrics)
    backend: str  # "cuda:0 (NVIDIA H100 80GB HBM3)", "cpu"
    episodes_active: int
    episode_cache_bytes: int
    episode_cache_limit_bytes: int
    queue_depth: int
    running: int
    memory_used_bytes: int
    memory_peak_bytes: int

    @classmethod
    def from_proto(cls, d) -> "DeviceInfo":
        return cls(
            name=d.name,
            backend=d.backend,
            episodes_active=d.episodes_active,
            episode_cache_bytes=d.episode_cache_bytes,
            episode_cache_limit_bytes=d.episode_cache_limit_bytes,
            queue_depth=d.queue_depth,
            running=d.running,
            memory_used_bytes=d.memory_used_bytes,
            memory_peak_bytes=d.memory_peak_bytes,
        )

    def describe(self) -> str:
        """One line: "cpu:0: 2 episodes, cache 0.1 of 4295.0 MB, queue 0 + 1 running, memory 0.9 MB (peak 1.0 MB)"."""
        return (f"{self.name}: {self.episodes_active} episodes, cache {self.episode_cache_bytes / 1e6:.1f} of "
                f"{self.episode_cache_limit_bytes / 1e6:.1f} MB, queue {self.queue_depth} + {self.running} running, "
                f"memory {self.memory_used_bytes / 1e6:.1f} MB (peak {self.memory_peak_bytes / 1e6:.1f} MB)")


Images = Union[np.ndarray, Mapping[str, np.ndarray]]

_ENUMS = {
    "precision": ("PRECISION_", pb2.Precision),
    "prefix_reuse": ("PREFIX_REUSE_", pb2.PrefixReuse),
    "attention": ("ATTENTION_IMPL_", pb2.AttentionImpl),
    "cuda_graphs": ("TOGGLE_", pb2.Toggle),
    "instruction_cache": ("TOGGLE_", pb2.Toggle),
}


def inference_options(options: Union[None, Mapping[str, Any], Any]):
    """An InferenceOptions message from a dict such as
    ``{"preset": "blurr", "num_steps": 1, "precision": "bf16", "cuda_graphs": "on"}`` (enum values
    by their short lower-case name), or the message itself."""
    if options is None:
        return pb2.InferenceOptions()
    if isinstance(options, pb2.InferenceOptions):
        return options
    msg = pb2.InferenceOptions()
    for key, value in dict(options).items():
        if key in ("preset",):
            msg.preset = str(value)
        elif key in ("num_steps", "steps"):
            msg.num_steps = int(value)
        elif key in _ENUMS:
            prefix, enum = _ENUMS[key]
            name = value if isinstance(value, str) else enum.Name(value)
            full = name if name.upper().startswith(prefix) else prefix + name.upper()
            try:
                setattr(msg, key, enum.Value(full))
            except ValueError:
                known = [n[len(prefix):].lower() for n in enum.keys() if not n.endswith("UNSPECIFIED")]
                raise ValueError(f"inference option {key} must be one of {known}, got {value!r}") from None
        else:
            raise ValueError(f"unknown inference option {key!r}")
    return msg


def new_episode_id(prefix: str = "ep") -> str:
    return f"{prefix}-{uuid.uuid4().hex[:16]}"


def _image_proto(camera: str, image) -> Any:
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"camera {camera!r}: an image must be uint8 [H, W, 3], got {a.dtype} {list(a.shape)}")
    a = np.ascontiguousarray(a)
    return pb2.Image(
        camera=camera,
        width=a.shape[1],
        height=a.shape[0],
        encoding=pb2.IMAGE_ENCODING_RAW_RGB8,
        data=a.tobytes(),
    )


class PolicyClient:
    """A connection to a BLURR policy server; see the module docstring for the contract."""

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        timeout: float = 10.0,
        stream_timeout: float = 3600.0,
        retry: RetryPolicy = RetryPolicy(),
        tls: bool = False,
        root_certificates: Union[None, str, bytes] = None,
        client_certificate: Union[None, str, bytes] = None,
        client_key: Union[None, str, bytes] = None,
        tls_server_name: Optional[str] = None,
        token: Optional[str] = None,
        max_receive_message_bytes: int = 64 << 20,
    ):
        """``root_certificates``, ``client_certificate``, ``client_key``: PEM bytes or a file path;
        any of them implies TLS. ``token``: sent as ``authorization: Bearer <token>``."""
        if not timeout > 0 or not stream_timeout > 0:
            raise ValueError("timeouts must be positive")
        if retry.max_attempts < 1:
            raise ValueError("retry.max_attempts must be >= 1")
        if token is not None and ("\n" in token or "\r" in token):
            raise ValueError("the bearer token contains a line break")
        self.target = target
        self.timeout = float(timeout)
        self.stream_timeout = float(stream_timeout)
        self.retry = retry
        options = [
            ("grpc.max_receive_message_length", int(max_receive_message_bytes)),
            ("grpc.max_send_message_length", -1),
            ("grpc.enable_retries", 0),  # our retry loop is the only one
            ("grpc.use_local_subchannel_pool", 1),  # one connection per client
        ]
        tls = tls or any(x is not None for x in (root_certificates, client_certificate, client_key))
        if tls:
            if (client_certificate is None) != (client_key is None):
                raise ValueError("mTLS needs both client_certificate and client_key")
            creds = grpc.ssl_channel_credentials(
                root_certificates=_pem(root_certificates),
                private_key=_pem(client_key),
                certificate_chain=_pem(client_certificate),
            )
            if tls_server_name:
                options.append(("grpc.ssl_target_name_override", tls_server_name))
            self._channel = grpc.secure_channel(target, creds, options=options)
        else:
            if tls_server_name:
                raise ValueError("tls_server_name given without TLS")
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb2_grpc.PolicyServiceStub(self._channel)
        self._auth = (("authorization", f"Bearer {token}"),) if token else ()
        self._info = None
        self._info_lock = threading.Lock()

    # ---- plumbing ------------------------------------------------------------------------------

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _metadata(self, episode_id: str = ""):
        md = self._auth
        if episode_id:
            md = md + ((EPISODE_ID_METADATA_KEY, episode_id),)
        return md

    def _call(self, method, request, timeout: Optional[float], episode_id: str = ""):
        deadline = time.monotonic() + (self.timeout if timeout is None else float(timeout))
        metadata = self._metadata(episode_id)
        attempt = 1
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PolicyError(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline passed before the call was sent")
            try:
                return method(request, timeout=remaining, metadata=metadata)
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.UNAVAILABLE or attempt >= self.retry.max_attempts:
                    raise PolicyError.from_rpc_error(e) from None
                sleep = self.retry.backoff_s(attempt, random.random())
                if time.monotonic() + sleep >= deadline:
                    raise PolicyError.from_rpc_error(e) from None
                time.sleep(sleep)
                attempt += 1

    def _observation(self, images: Images, state, noise) -> Any:
        obs = pb2.Observation()
        if isinstance(images, np.ndarray) or hasattr(images, "__array__") and not isinstance(images, Mapping):
            cameras = self.server_info().cameras
            if not cameras:
                raise ValueError("the server's model has no cameras")
            images = {cameras[0]: images}
        for camera, image in images.items():
            obs.images.append(_image_proto(camera, image))
        if state is not None:
            obs.state.extend(np.asarray(state, dtype=np.float32).ravel().tolist())
        if noise is not None:
            obs.noise.extend(np.asarray(noise, dtype=np.float32).ravel().tolist())
        return obs

    def act_request(self, episode_id: str, images: Images, state=None, *, noise=None, capture_timestamp_ns=None):
        """The ActRequest message ``act`` would send (for batch_act, or to send it yourself)."""
        return pb2.ActRequest(
            episode_id=episode_id,
            observation=self._observation(images, state, noise),
            capture_timestamp_ns=int(time.time_ns() if capture_timestamp_ns is None else capture_timestamp_ns),
        )

    # ---- the RPCs ------------------------------------------------------------------------------

    def server_info(self, timeout: Optional[float] = None, *, refresh: bool = False):
        """GetServerInfoResponse (cached after the first call unless ``refresh``)."""
        with self._info_lock:
            if self._info is None or refresh:
                self._info = self._call(self._stub.GetServerInfo, pb2.GetServerInfoRequest(), timeout)
            return self._info

    def devices(self, timeout: Optional[float] = None) -> List[DeviceInfo]:
        """The server's devices with their load now (a fresh GetServerInfo), in the server's order."""
        return [DeviceInfo.from_proto(d) for d in self.server_info(timeout, refresh=True).devices]

    def start_episode(
        self,
        instruction: str,
        *,
        episode_id: Optional[str] = None,
        options=None,
        noise_seed: Optional[int] = None,
        timeout: Optional[float] = None,
    ) -> "Episode":
        """Starts (or, with an existing ID, replaces) an episode. The ID is chosen here when not
        given, so that the x-episode-id metadata can route even the first call."""
        episode_id = episode_id or new_episode_id()
        request = pb2.StartEpisodeRequest(
            episode_id=episode_id,
            instruction=instruction,
            options=inference_options(options),
            noise_seed=0 if noise_seed is None else int(noise_seed),
            has_noise_seed=noise_seed is not None,
        )
        response = self._call(self._stub.StartEpisode, request, timeout, episode_id)
        return Episode(self, EpisodeInfo.from_proto(response), instruction)

    def act(
        self,
        episode_id: str,
        images: Images,
        state=None,
        *,
        noise=None,
        capture_timestamp_ns: Optional[int] = None,
        timeout: Optional[float] = None,
    ) -> ActResult:
        """One chunk. ``images``: {camera: uint8 [H, W, 3]}, or one array for the first camera;
        ``state``: the raw robot state (state_dim floats)."""
        request = self.act_request(episode_id, images, state, noise=noise, capture_timestamp_ns=capture_timestamp_ns)
        return ActResult.from_proto(self._call(self._stub.Act, request, timeout, episode_id))

    def batch_act(self, requests: Sequence[Any], timeout: Optional[float] = None) -> List[Union[ActResult, PolicyError]]:
        """BatchAct. ``requests``: ActRequest messages (see ``act_request``) or (episode_id, images,
        state) tuples. Returns, in order, an ActResult or a PolicyError per item. More requests
        than the server takes in one call (GetServerInfo's max_batch_act_items) go as several
        calls, one after another, each with ``timeout``."""
        messages = []
        for r in requests:
            if isinstance(r, pb2.ActRequest):
                messages.append(r)
            else:
                episode_id, images, state = (tuple(r) + (None,))[:3]
                messages.append(self.act_request(episode_id, images, state))
        limit = len(messages)
        if len(messages) > 1:
            # 0 from a server that predates the field: it is sent whole (the server says if it is too many).
            limit = self.server_info(timeout).max_batch_act_items or len(messages)
        out: List[Union[ActResult, PolicyError]] = []
        for start in range(0, len(messages), max(limit, 1)):
            batch = pb2.BatchActRequest(requests=messages[start : start + limit])
            response = self._call(self._stub.BatchAct, batch, timeout)
            if len(response.items) != len(batch.requests):
                raise PolicyError(
                    grpc.StatusCode.INTERNAL,
                    f"BatchAct sent {len(batch.requests)} requests but got {len(response.items)} items back",
                )
            for item in response.items:
                if item.code != 0:
                    out.append(PolicyError.from_code_number(item.code, item.message))
                else:
                    out.append(ActResult.from_proto(item.response))
        return out

    def end_episode(self, episode_id: str, timeout: Optional[float] = None) -> int:
        """Frees the episode; returns the number of Acts it served."""
        response = self._call(self._stub.EndEpisode, pb2.EndEpisodeRequest(episode_id=episode_id), timeout, episode_id)
        return response.acts

    def stream(self, episode_id: str, timeout: Optional[float] = None) -> "ActStream":
        """A StreamAct stream for one episode (``timeout`` bounds the whole stream)."""
        return ActStream(self, episode_id, self.stream_timeout if timeout is None else float(timeout))


class Episode:
    """A started episode: its geometry (``info``) plus shortcuts to act on it and end it."""

    def __init__(self, client: PolicyClient, info: EpisodeInfo, instruction: str):
        self.client = client
        self.info = info
        self.instruction = instruction

    @property
    def id(self) -> str:
        return self.info.episode_id

    def act(self, images: Images, state=None, **kwargs) -> ActResult:
        """One chunk: ``images`` as in PolicyClient.act (one array goes to this episode's first
        camera); ``state`` defaults to zeros of the episode's state_dim."""
        if isinstance(images, np.ndarray):
            images = {self.info.cameras[0]: images}
        if state is None and self.info.state_dim > 0:
            state = np.zeros(self.info.state_dim, dtype=np.float32)
        return self.client.act(self.id, images, state, **kwargs)

    def end(self, timeout: Optional[float] = None) -> int:
        return self.client.end_episode(self.id, timeout)


_END = object()


class ActStream:
    """One StreamAct stream: ``act`` sends one request and returns its response (in order). An
    error of one request raises PolicyError and leaves the stream open; a broken stream raises its
    status on every later call. Not retried."""

    def __init__(self, client: PolicyClient, episode_id: str, timeout: float):
        self._client = client
        self.episode_id = episode_id
        self._requests: "queue.Queue" = queue.Queue()
        self._responses = client._stub.StreamAct(
            iter(self._requests.get, _END), timeout=timeout, metadata=client._metadata(episode_id)
        )
        self._broken: Optional[PolicyError] = None
        self._closed = False

    def act(self, images: Images, state=None, *, noise=None, capture_timestamp_ns=None) -> ActResult:
        if self._broken is not None:
            raise self._broken
        if self._closed:
            raise PolicyError(grpc.StatusCode.FAILED_PRECONDITION, "the stream is closed")
        self._requests.put(
            self._client.act_request(self.episode_id, images, state, noise=noise, capture_timestamp_ns=capture_timestamp_ns)
        )
        try:
            response = next(self._responses)
        except StopIteration:
            self._broken = PolicyError(grpc.StatusCode.UNAVAILABLE, "the server closed the StreamAct stream")
            raise self._broken from None
        except grpc.RpcError as e:
            self._broken = PolicyError.from_rpc_error(e)
            raise self._broken from None
        if response.code != 0:
            raise PolicyError.from_code_number(response.code, response.message)
        return ActResult.from_proto(response.response)

    def close(self) -> None:
        """Half-closes the stream and waits (within its deadline) for the server to finish it."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(_END)
        try:
            for _ in self._responses:
                pass
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.CANCELLED and self._broken is None:
                self._broken = PolicyError.from_rpc_error(e)

    def cancel(self) -> None:
        self._closed = True
        self._responses.cancel()

    def __enter__(self) -> "ActStream":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.cancel()


def _pem(value: Union[None, str, bytes]) -> Optional[bytes]:
    if value is None:
        return None
    if isinstance(value, bytes):
        return value
    with open(value, "rb") as f:
        return f.read()
