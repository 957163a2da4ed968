"""PolicyClient against an in-process fake PolicyService (no BLURR server needed): retries,
deadlines, metadata, error codes, numpy conversion, BatchAct items, StreamAct."""

import socket
import threading
import time
from concurrent import futures

import grpc
import numpy as np
import pytest

from blurr_client import PolicyClient, PolicyError, RetryPolicy, inference_options, pb2
from blurr_client._proto import pb2_grpc


class FakeService(pb2_grpc.PolicyServiceServicer):
    def __init__(self):
        self.lock = threading.Lock()
        self.unavailable_left = 0  # answer UNAVAILABLE this many times first
        self.metadata = []  # (method, dict) per call
        self.remaining = []  # time_remaining() per call
        self.acts = []
        self.max_batch_act_items = 0  # GetServerInfo's (0: an older server, no limit said)
        self.batch_sizes = []  # requests per BatchAct call

    def _enter(self, method, context):
        with self.lock:
            self.metadata.append((method, dict(context.invocation_metadata())))
            self.remaining.append(context.time_remaining())
            if self.unavailable_left > 0:
                self.unavailable_left -= 1
                context.abort(grpc.StatusCode.UNAVAILABLE, "warming up")

    def GetServerInfo(self, request, context):
        self._enter("GetServerInfo", context)
        return pb2.GetServerInfoResponse(
            cameras=["base_0_rgb", "left_wrist_0_rgb"], state_dim=2, horizon=3, action_dim=2, device="cuda:0 (A), cuda:1 (A)",
            max_batch_act_items=self.max_batch_act_items,
            devices=[
                pb2.DeviceInfo(name="cuda:0", backend="cuda:0 (A)", episodes_active=3, episode_cache_bytes=3_000_000,
                               episode_cache_limit_bytes=8_000_000, queue_depth=2, running=1,
                               memory_used_bytes=5_000_000, memory_peak_bytes=6_000_000),
                pb2.DeviceInfo(name="cuda:1", backend="cuda:1 (A)", episodes_active=1, episode_cache_bytes=1_000_000,
                               episode_cache_limit_bytes=8_000_000),
            ])

    def StartEpisode(self, request, context):
        self._enter("StartEpisode", context)
        return pb2.StartEpisodeResponse(
            episode_id=request.episode_id, cameras=["base_0_rgb"], state_dim=2, horizon=3, action_dim=2,
            noise_seed=request.noise_seed if request.has_noise_seed else 99, device="cuda:1",
        )

    def _chunk(self, request):
        obs = request.observation
        if not obs.images:
            return None, (grpc.StatusCode.INVALID_ARGUMENT, "no image")
        img = obs.images[0]
        if len(img.data) != img.width * img.height * 3:
            return None, (grpc.StatusCode.INVALID_ARGUMENT, "image bytes disagree with its size")
        # actions[r, c] = first pixel + state[c] + 10 r, so the test can check the round trip.
        first = img.data[0]
        actions = [first + obs.state[c] + 10 * r for r in range(3) for c in range(2)]
        return pb2.ActResponse(
            episode_id=request.episode_id, horizon=3, action_dim=2, actions=actions,
            capture_timestamp_ns=request.capture_timestamp_ns,
            timing=pb2.ActTiming(engine_s=0.002, total_s=0.003, batch_size=1),
        ), None

    def Act(self, request, context):
        self._enter("Act", context)
        self.acts.append(request)
        response, error = self._chunk(request)
        if error:
            context.abort(*error)
        return response

    def BatchAct(self, request, context):
        self._enter("BatchAct", context)
        with self.lock:
            self.batch_sizes.append(len(request.requests))
        out = pb2.BatchActResponse()
        for r in request.requests:
            response, error = self._chunk(r)
            if error:
                out.items.add(code=error[0].value[0], message=error[1])
            else:
                out.items.add(code=0, response=response)
        return out

    def StreamAct(self, request_iterator, context):
        self._enter("StreamAct", context)
        for r in request_iterator:
            response, error = self._chunk(r)
            if error:
                yield pb2.StreamActResponse(code=error[0].value[0], message=error[1])
            else:
                yield pb2.StreamActResponse(code=0, response=response)

    def EndEpisode(self, request, context):
        self._enter("EndEpisode", context)
        if request.episode_id != "ep-known":
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown episode '{request.episode_id}'")
        return pb2.EndEpisodeResponse(acts=7)


@pytest.fixture
def fake():
    service = FakeService()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb2_grpc.add_PolicyServiceServicer_to_server(service, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        yield service, f"127.0.0.1:{port}"
    finally:
        server.stop(grace=None)


def image(value, h=4, w=5):
    return np.full((h, w, 3), value, dtype=np.uint8)


def test_act_numpy_round_trip_metadata_and_deadline(fake):
    service, target = fake
    with PolicyClient(target, timeout=5.0, token="s3cret") as client:
        episode = client.start_episode("pick", episode_id="ep-1", noise_seed=5, options={"preset": "blurr"})
        assert episode.id == "ep-1" and episode.info.noise_seed == 5 and episode.info.cameras == ("base_0_rgb",)
        result = client.act("ep-1", {"base_0_rgb": image(7)}, [0.5, -1.0], capture_timestamp_ns=1234)
    assert result.actions.dtype == np.float32 and result.actions.shape == (3, 2)
    np.testing.assert_allclose(result.actions, [[7.5, 6.0], [17.5, 16.0], [27.5, 26.0]])
    assert result.capture_timestamp_ns == 1234 and result.timing.engine_s == pytest.approx(0.002)
    sent = service.acts[0].observation.images[0]
    assert (sent.camera, sent.width, sent.height, sent.encoding) == ("base_0_rgb", 5, 4, pb2.IMAGE_ENCODING_RAW_RGB8)
    for method, md in service.metadata:
        assert md["authorization"] == "Bearer s3cret"
        assert md["x-episode-id"] == "ep-1"
    # Every call carried the client's deadline (the wire format rounds it up a little).
    assert all(r is not None and 3.0 < r <= 5.1 for r in service.remaining), service.remaining


def test_episode_placement_and_devices(fake):
    service, target = fake
    with PolicyClient(target) as client:
        episode = client.start_episode("pick", episode_id="ep-p")
        assert episode.info.device == "cuda:1"
        devices = client.devices()
        assert [d.name for d in devices] == ["cuda:0", "cuda:1"]
        d0 = devices[0]
        assert (d0.backend, d0.episodes_active, d0.episode_cache_bytes, d0.queue_depth, d0.running) == (
            "cuda:0 (A)", 3, 3_000_000, 2, 1)
        assert d0.describe() == ("cuda:0: 3 episodes, cache 3.0 of 8.0 MB, queue 2 + 1 running, "
                                 "memory 5.0 MB (peak 6.0 MB)")
        client.devices()  # fresh each time: the load changes
    assert sum(1 for method, _ in service.metadata if method == "GetServerInfo") == 2


def test_single_array_goes_to_the_servers_first_camera(fake):
    service, target = fake
    with PolicyClient(target) as client:
        client.act("ep-2", image(1), [0, 0])
    assert service.acts[0].observation.images[0].camera == "base_0_rgb"
    assert "x-episode-id" not in dict(service.metadata[0][1])  # GetServerInfo names no episode


def test_unavailable_is_retried_with_backoff(fake):
    service, target = fake
    service.unavailable_left = 2
    retry = RetryPolicy(max_attempts=3, initial_backoff_s=0.05, jitter=0.0)
    with PolicyClient(target, retry=retry) as client:
        t0 = time.monotonic()
        info = client.server_info()
        elapsed = time.monotonic() - t0
    assert info.state_dim == 2
    assert len(service.metadata) == 3
    assert elapsed >= 0.05 + 0.1 - 0.01  # slept 50 ms, then 100 ms


def test_retries_are_bounded(fake):
    service, target = fake
    service.unavailable_left = 10
    with PolicyClient(target, retry=RetryPolicy(max_attempts=2, initial_backoff_s=0.01)) as client:
        with pytest.raises(PolicyError) as e:
            client.server_info()
    assert e.value.code == grpc.StatusCode.UNAVAILABLE and "warming up" in e.value.message
    assert len(service.metadata) == 2


def test_other_codes_are_not_retried(fake):
    service, target = fake
    with PolicyClient(target) as client:
        with pytest.raises(PolicyError) as e:
            client.end_episode("ep-nope")
        assert client.end_episode("ep-known") == 7
    assert e.value.code == grpc.StatusCode.NOT_FOUND and "ep-nope" in e.value.message
    assert len(service.metadata) == 2


def test_deadline_bounds_retries():
    # A port nobody listens on: every attempt is UNAVAILABLE; the 0.3 s deadline stops the 1 s sleeps.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    retry = RetryPolicy(max_attempts=10, initial_backoff_s=1.0, jitter=0.0)
    with PolicyClient(f"127.0.0.1:{port}", timeout=0.3, retry=retry) as client:
        t0 = time.monotonic()
        with pytest.raises(PolicyError) as e:
            client.server_info()
        assert time.monotonic() - t0 < 1.0
    assert e.value.code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


def test_batch_act_items_succeed_or_fail_on_their_own(fake):
    service, target = fake
    with PolicyClient(target) as client:
        good = client.act_request("ep-a", {"base_0_rgb": image(3)}, [1, 2])
        bad = client.act_request("ep-b", {"base_0_rgb": image(3)}, [1, 2])
        bad.observation.images[0].data = b"\x00"  # bytes disagree with the size
        results = client.batch_act([good, bad, ("ep-c", {"base_0_rgb": image(9)}, [0, 0])])
    assert results[0].actions[0].tolist() == [4.0, 5.0]
    assert isinstance(results[1], PolicyError) and results[1].code == grpc.StatusCode.INVALID_ARGUMENT
    assert results[2].actions[2].tolist() == [29.0, 29.0]


def test_batch_act_splits_what_one_call_cannot_carry(fake):
    service, target = fake
    service.max_batch_act_items = 2
    with PolicyClient(target) as client:
        requests = [(f"ep-{i}", {"base_0_rgb": image(i)}, [0, 0]) for i in range(5)]
        bad = client.act_request("ep-bad", {"base_0_rgb": image(3)}, [0, 0])
        bad.observation.images[0].data = b"\x00"
        results = client.batch_act(requests[:3] + [bad] + requests[3:])
        single = client.batch_act(requests[:1])
    assert service.batch_sizes == [2, 2, 2, 1]  # 6 items in calls of at most 2, then one alone
    assert [r.actions[0, 0] for i, r in enumerate(results) if i != 3] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert isinstance(results[3], PolicyError) and results[3].code == grpc.StatusCode.INVALID_ARGUMENT
    assert single[0].actions[0, 0] == 0.0
    assert [m for m, _ in service.metadata].count("GetServerInfo") == 1  # read once, then cached


def test_stream_act_in_order_errors_keep_the_stream_open(fake):
    service, target = fake
    with PolicyClient(target) as client:
        with client.stream("ep-s") as stream:
            a = stream.act({"base_0_rgb": image(1)}, [0, 0])
            with pytest.raises(PolicyError) as e:
                stream.act({}, [0, 0])  # no image: this request fails, the stream goes on
            b = stream.act({"base_0_rgb": image(2)}, [0, 0])
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert a.actions[0, 0] == 1.0 and b.actions[0, 0] == 2.0
    assert dict(service.metadata[0][1])["x-episode-id"] == "ep-s"


def test_client_side_validation():
    with PolicyClient("127.0.0.1:1") as client:
        with pytest.raises(ValueError, match="uint8"):
            client.act_request("e", {"base_0_rgb": np.zeros((4, 4, 3), dtype=np.float32)})
        with pytest.raises(ValueError, match="uint8"):
            client.act_request("e", {"base_0_rgb": np.zeros((4, 4), dtype=np.uint8)})
    with pytest.raises(ValueError):
        PolicyClient("127.0.0.1:1", timeout=0)
    with pytest.raises(ValueError):
        PolicyClient("127.0.0.1:1", token="a\nb")
    with pytest.raises(ValueError):
        PolicyClient("127.0.0.1:1", tls_server_name="x")


def test_inference_options_and_backoff():
    o = inference_options({"preset": "pi0", "steps": 3, "precision": "bf16", "prefix_reuse": "per_act",
                           "attention": "FUSED", "cuda_graphs": "off", "instruction_cache": "on"})
    assert (o.preset, o.num_steps, o.precision, o.prefix_reuse, o.attention, o.cuda_graphs, o.instruction_cache) == (
        "pi0", 3, pb2.PRECISION_BF16, pb2.PREFIX_REUSE_PER_ACT, pb2.ATTENTION_IMPL_FUSED, pb2.TOGGLE_OFF, pb2.TOGGLE_ON)
    with pytest.raises(ValueError, match="precision"):
        inference_options({"precision": "fp8"})
    with pytest.raises(ValueError):
        inference_options({"warp": 9})
    r = RetryPolicy(initial_backoff_s=0.1, max_backoff_s=0.5, multiplier=2.0, jitter=0.2)
    assert r.backoff_s(1, 0.5) == pytest.approx(0.1)
    assert r.backoff_s(3, 0.5) == pytest.approx(0.4)
    assert r.backoff_s(5, 0.5) == pytest.approx(0.5)  # capped
    assert r.backoff_s(1, 0.0) == pytest.approx(0.08) and r.backoff_s(1, 1.0) == pytest.approx(0.12)
