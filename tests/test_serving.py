"""Serving: the wire codec, the policy server (batching, validation, fuzzing), the robot-side chunk
executor with a fake clock, and serving every policy of an evaluation (rollouts: tests/test_rollouts.py)."""

from __future__ import annotations

import http.client
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from chorus_client import ChunkExecutor, PolicyClient, PolicyError, execution_chunk, packb, unpackb
from chorus_client.msgpack_numpy import FrameError, check_structure
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from chorus.cli import main
from chorus.policy import ObservationError, Policy, Query
from chorus.serving.server import PolicyServer
from chorus.training.presets import get_preset
from chorus.training.trainer import train


# ------------------------------------------------------------------------------------------- the codec
def test_codec_round_trip_and_refusals() -> None:
    msg = {"state": np.arange(7, dtype=np.float32), "img": np.zeros((4, 5, 3), np.uint8), "n": np.int64(3), "s": "x"}
    back = unpackb(packb(msg))
    assert back["state"].dtype == np.float32 and np.array_equal(back["state"], msg["state"])
    assert back["img"].shape == (4, 5, 3) and back["n"] == 3 and back["s"] == "x"
    with pytest.raises(TypeError):
        packb({"x": np.array([object()])})
    # openpi's packer writes bytes keys; those decode too.
    openpi = msgpack.packb({"a": {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "<f4", b"shape": (2,)}})
    assert unpackb(openpi)["a"].tolist() == [0.0, 0.0]
    bad = [
        {"__ndarray__": True, "data": b"\x00" * 8, "dtype": "|O", "shape": [1]},  # object dtype: never
        {"__ndarray__": True, "data": b"\x00" * 7, "dtype": "<f4", "shape": [2]},  # bytes do not match
        {"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [1 << 40, 1 << 20]},  # huge
        {"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [-1]},
        {"__ndarray__": True, "dtype": "<f4", "shape": [1]},  # no data
    ]
    for b in bad:
        with pytest.raises(FrameError):
            unpackb(msgpack.packb({"x": b}))
    with pytest.raises(FrameError):
        unpackb(b"\xc1\xff\x00garbage")
    with pytest.raises(FrameError, match="over the limit"):
        unpackb(packb({"x": np.zeros(100)}), max_bytes=50)
    # Structure first: counted from the headers, before anything is built.
    # 35 items: the map, 4 keys, and e.g. the state's array map of 4 keys, 4 values and a shape of 1
    assert check_structure(packb(msg), max_items=100, max_depth=4) == 35
    assert unpackb(packb(msg), max_items=35, max_depth=3)["s"] == "x"  # map -> array map -> shape list
    with pytest.raises(FrameError, match="more than 34 items"):
        unpackb(packb(msg), max_items=34)
    with pytest.raises(FrameError, match="deeper than 2 levels"):
        unpackb(packb(msg), max_items=100, max_depth=2)
    n = 1 << 24
    with pytest.raises(FrameError, match="more than 1024 items"):  # 16 MiB of empty lists: refused unbuilt
        unpackb(b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n, max_items=1024)
    for bad, why in ((b"\xc1", "reserved"), (b"\x92\x01", "declares more items"), (b"\x91\x01\x02", "bytes after"),
                     (b"\xc4\x05ab", "truncated"), (b"\xdb\xff\xff\xff\xff", "truncated")):  # fmt: skip
        with pytest.raises(FrameError, match=why):
            check_structure(bad, max_items=100, max_depth=8)


# -------------------------------------------------------------------------------------- the executor
class FakeRequester:
    """Replies with a chosen chunk ``delay`` ticks after each request (or never, when delay is None)."""

    def __init__(self, make_chunk, delay: int | None) -> None:
        self.make_chunk, self.delay = make_chunk, delay
        self.pending: tuple[int, dict] | None = None
        self.asked: list[int] = []

    @property
    def busy(self) -> bool:
        return self.pending is not None

    def submit(self, obs, tick: int) -> None:
        self.pending = (tick, obs)
        self.asked.append(tick)

    def poll(self, tick: int):
        if self.pending is None or self.delay is None or tick < self.pending[0] + self.delay:
            return None
        q, _ = self.pending
        self.pending = None
        return self.make_chunk(q), q


def chunk_for(q: int, h: int = 10) -> np.ndarray:
    """Chunk computed at tick q: action i is q + i (it names the tick it is meant for)."""
    return (q + np.arange(h, dtype=np.float32))[:, None].repeat(2, axis=1)


def test_executor_drops_elapsed_actions_and_asks_early() -> None:
    req = FakeRequester(chunk_for, delay=2)
    ex = ChunkExecutor(req, hz=10, execute=6, low=[-100, -100], high=[100, 100], expected_latency_s=0.2,
                       initial=np.zeros(2))  # fmt: skip
    cmds = [ex.tick({}) for _ in range(30)]
    # Until the first chunk arrives the initial command is held; from then on every command is the
    # action meant for exactly that tick: the actions that elapsed during inference were dropped.
    assert [c[0] for c in cmds[:2]] == [0.0, 0.0]
    assert all(c[0] == k for k, c in enumerate(cmds) if k >= 2)
    assert ex.stats.dropped == 2 * ex.stats.chunks and ex.stats.latency_ticks[-1] == 2
    # The next chunk is asked for lead = latency + 1 ticks before the 6 executed actions run out, so
    # each chunk runs execute - 1 ticks (one tick of margin) before the next takes over.
    assert req.asked[:4] == [0, 5, 10, 15] and ex.lead == 3


def test_executor_holds_on_stall_and_refuses_bad_chunks() -> None:
    calls = {"n": 0}

    def make(q: int) -> np.ndarray:
        calls["n"] += 1
        return chunk_for(q) if calls["n"] == 1 else np.full((10, 2), np.nan, np.float32)

    req = FakeRequester(make, delay=1)
    ex = ChunkExecutor(req, hz=10, execute=4, low=[-100, -100], high=[5, 100], deadline_s=0.3)
    cmds = [ex.tick({}) for _ in range(20)]
    assert cmds[0] is None  # nothing to do before the first chunk (no initial command given)
    assert [c[1] for c in cmds[1:5]] == [1.0, 2.0, 3.0, 4.0]
    assert max(c[0] for c in cmds[1:]) == 5.0  # clipped to the limit
    assert ex.stats.refused >= 1  # the NaN chunk never reached the robot
    assert all(np.isfinite(c).all() for c in cmds[1:])
    assert ex.stats.held > 0 and cmds[-1][1] == cmds[-2][1]  # holding the last good command
    # A server that never answers: the old chunk runs past the execution chunk only until the deadline.
    ex2 = ChunkExecutor(FakeRequester(chunk_for, delay=None), hz=10, execute=4, low=[-100] * 2, high=[100] * 2,
                        deadline_s=0.3, initial=np.full(2, 7.0))  # fmt: skip
    cmds2 = [ex2.tick({})[0] for _ in range(10)]
    assert cmds2 == [7.0] * 10 and ex2.stats.requests == 1


def test_executor_blend_cross_fades_chunk_boundaries() -> None:
    # Every chunk computed at tick q plans the value 100·(number of chunks so far) for all of its ticks,
    # so each new chunk disagrees with the old one's plan by 100.
    n = {"chunks": 0}

    def make(q: int) -> np.ndarray:
        n["chunks"] += 1
        return np.full((10, 2), 100.0 * n["chunks"], np.float32)

    def run(blend: int) -> list[float]:
        n["chunks"] = 0
        ex = ChunkExecutor(FakeRequester(make, delay=1), hz=10, execute=5, low=[-1e4] * 2, high=[1e4] * 2,
                           expected_latency_s=0.1, blend=blend)  # fmt: skip
        return [float(c[0]) for c in [ex.tick({}) for _ in range(12)][1:]]

    hard = run(0)
    assert hard[:5] == [100.0] * 4 + [200.0]  # the second chunk takes over at once
    soft = run(3)
    i = soft.index(next(v for v in soft if v != 100.0))
    # Over the 3 blend ticks the command moves 1/4, 2/4, 3/4 of the way, then follows the new chunk.
    assert soft[i : i + 4] == [125.0, 150.0, 175.0, 200.0]
    assert i == hard.index(200.0)  # blending changes values, not when chunks arrive
    with pytest.raises(ValueError, match="blend"):
        ChunkExecutor(FakeRequester(make, delay=1), hz=10, execute=5, low=[0], high=[1], blend=-1)


def test_executor_gripper_dead_band_opens_small_commands_only() -> None:
    # dim 1 is a gripper on [0, 2]; every chunk plans the gripper at 0.1, 0.9, 1.5 (of 2) and dim 0 at 0.1
    plan = np.array([[0.1, 0.1], [0.1, 0.9], [0.1, 1.5]] * 4, np.float32)
    mk = lambda q: plan  # noqa: E731

    def run(**kw) -> np.ndarray:
        ex = ChunkExecutor(FakeRequester(mk, delay=1), hz=10, execute=12, low=[0, 0], high=[2, 2],
                           initial=np.zeros(2), **kw)  # fmt: skip
        return np.stack([ex.tick({}) for _ in range(7)])[1:]  # ticks 1..6 run the chunk asked at tick 0

    np.testing.assert_allclose(run(), plan[1:7])  # no gripper dims named: the plan as it is
    np.testing.assert_allclose(run(grippers=[1], open_below=0.0), plan[1:7])  # the band turned off
    cut = run(grippers=[1], open_below=0.5)  # below half the range (1.0) -> fully open (low = 0)
    np.testing.assert_allclose(cut[:, 1], [0.0, 1.5, 0.0, 0.0, 1.5, 0.0])
    np.testing.assert_allclose(cut[:, 0], 0.1)  # other dims untouched, however small
    with pytest.raises(ValueError, match="open_below"):
        ChunkExecutor(FakeRequester(mk, delay=0), hz=10, execute=4, low=[0], high=[1], grippers=[0], open_below=1.0)
    with pytest.raises(ValueError, match="outside"):
        ChunkExecutor(FakeRequester(mk, delay=0), hz=10, execute=4, low=[0], high=[1], grippers=[3], open_below=0.5)


def test_execution_chunks_scale_with_the_rate() -> None:
    assert (execution_chunk(30), execution_chunk(15), execution_chunk(10, 3.0)) == (40, 20, 30)


# ------------------------------------------------------------------------------------------ the server
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("serve") / "runs"
    cfg = get_preset("debug").replace(exp_name="s", runs_dir=str(runs), num_steps=1, val_every=0, save_every=1)
    return train(cfg, show_progress=False).checkpoint


@pytest.fixture(scope="module")
def server(checkpoint: Path):
    srv = PolicyServer(Policy.load(checkpoint), port=0, max_batch=8, window_ms=200.0, api_key="k")
    port = srv.start_in_thread()
    yield srv, port
    srv.stop()


def good_obs(policy: Policy, robot: str, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    spec = policy.robots[robot].spec
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    return {"images": images, "state": rng.normal(size=spec.state_dim).astype(np.float32)}


def test_two_robots_query_at_once_and_get_their_own_layouts(server) -> None:
    srv, port = server
    pol = srv.policy
    replies: dict[str, dict] = {}
    barrier = threading.Barrier(2)

    def robot(name: str) -> None:
        with PolicyClient("127.0.0.1", port, robot=name, api_key="k") as c:
            barrier.wait()
            replies[name] = c.infer(good_obs(pol, name))

    before = len(srv.batcher.batches)
    threads = [threading.Thread(target=robot, args=(n,)) for n in ("kinova", "yam")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for name, r in replies.items():
        spec = pol.robots[name].spec
        a = r["actions"]
        assert a.shape == (pol.horizon, spec.action_dim) and a.dtype == np.float32
        assert (a >= spec.action_low - 1e-6).all() and (a <= spec.action_high + 1e-6).all()
    assert replies["kinova"]["actions"].shape[1] == 11 and replies["yam"]["actions"].shape[1] == 7
    for name in ("kinova", "yam"):  # the metadata says which dims are grippers (the executor's dead band)
        meta = pol.metadata()["robots"][name]
        assert [meta["action_names"][i] for i in meta["gripper_dims"]] == ["gripper"]
    assert 2 in srv.batcher.batches[before:]  # one forward pass for both robots
    assert replies["kinova"]["server_timing"]["batch_size"] == 2


def test_a_batch_does_not_wait_for_company_that_cannot_come() -> None:
    """With every sender's query in it a batch runs at once (a 30 s window is never waited out); while
    another sender could still send, it waits its window."""
    import asyncio

    from chorus.serving.batcher import MicroBatcher

    def infer(queries):
        return [np.zeros(1) for _ in queries]

    async def run(senders: int, queries: int, window_ms: float):
        b = MicroBatcher(infer, max_batch=8, window_ms=window_ms, senders=lambda: senders)
        b.start()
        try:
            out = await asyncio.wait_for(
                asyncio.gather(*(b.submit(Query("r", {})) for _ in range(queries))), timeout=10.0
            )
        finally:
            await b.stop()
        return b.batches, [t for _, t in out]

    batches, _ = asyncio.run(run(1, 1, 30_000.0))  # a lone robot: straight to the model
    assert batches == [1]
    batches, timings = asyncio.run(run(2, 2, 30_000.0))  # both robots in: one batch, no waiting
    assert batches == [2] and all(t.batch_size == 2 for t in timings)
    batches, timings = asyncio.run(run(2, 1, 300.0))  # the other robot could still send: wait the window
    assert batches == [1] and timings[0].queue_ms >= 290.0


def test_batched_answers_are_the_single_answers(checkpoint: Path) -> None:
    import torch

    pol = Policy.load(checkpoint)
    qs = [Query("kinova", good_obs(pol, "kinova", 1)), Query("yam", good_obs(pol, "yam", 2))]
    noise = torch.randn(2, pol.horizon, 32, generator=torch.Generator().manual_seed(0))
    both = pol.infer_batch(qs, noise=noise)
    for i, q in enumerate(qs):
        alone = pol.infer(q.robot, q.obs, noise=noise[i : i + 1])
        assert np.allclose(both[i], alone, atol=1e-5)


def test_noise_scale_multiplies_the_starting_noise_and_zero_is_deterministic(checkpoint: Path) -> None:
    import torch

    from chorus.errors import ChorusError

    standard, still = Policy.load(checkpoint, noise_scale=1.0), Policy.load(checkpoint, noise_scale=0.0)
    half = Policy.load(checkpoint, noise_scale=0.5)
    assert Policy.load(checkpoint).noise_scale == 0.0  # the library's default: deterministic, as evaluated
    obs = good_obs(standard, "kinova", 3)
    draws = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        draws.append(standard.infer("kinova", obs))
    assert not np.allclose(draws[0], draws[1], atol=1e-4)  # standard sampling: another draw, another chunk
    torch.manual_seed(1)
    a = still.infer("kinova", obs)
    torch.manual_seed(2)
    assert np.array_equal(a, still.infer("kinova", obs))  # scale 0: one chunk per observation
    zero = torch.zeros(1, standard.horizon, 32)
    assert np.allclose(a, standard.infer("kinova", obs, noise=zero), atol=1e-6)
    torch.manual_seed(7)
    eps = torch.randn(1, standard.horizon, 32)
    torch.manual_seed(7)
    assert np.allclose(half.infer("kinova", obs), standard.infer("kinova", obs, noise=0.5 * eps), atol=1e-5)
    assert still.metadata()["noise_scale"] == 0.0 and standard.metadata()["noise_scale"] == 1.0
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ChorusError, match="noise scale must be a finite number >= 0"):
            Policy.load(checkpoint, noise_scale=bad)


def test_rollout_refuses_a_bad_noise_scale_before_loading(checkpoint: Path, capsys) -> None:
    assert main(["rollout", str(checkpoint), "basket_lift", "--noise-scale", "-1"]) == 2
    assert "noise scale must be a finite number >= 0" in capsys.readouterr().err
    args = ["rollout", str(checkpoint), "basket_lift", "--server", "127.0.0.1:9", "--noise-scale", "1"]
    assert main(args) == 2
    assert "pass it to `chorus serve`" in capsys.readouterr().err


def test_malformed_frames_get_an_error_and_leave_others_alone(server) -> None:
    srv, port = server
    pol = srv.policy
    steady = PolicyClient("127.0.0.1", port, robot="yam", api_key="k")  # a robot mid-session throughout
    assert steady.request(good_obs(pol, "yam")).shape == (pol.horizon, 7)
    rng = np.random.default_rng(0)
    ok = good_obs(pol, "kinova")
    float_img = {**ok, "images": {k: v.astype(np.float32) for k, v in ok["images"].items()}}
    nan_state = {**ok, "state": np.full(11, np.nan, np.float32)}
    huge = msgpack.packb({"robot": "kinova", "state": {"__ndarray__": True, "data": b"", "dtype": "<f4",
                                                      "shape": [1 << 30, 1 << 30]}})  # fmt: skip
    frames = [
        rng.bytes(64),
        rng.bytes(5000),
        b"",
        "a text frame",
        packb([1, 2, 3]),
        packb({"robot": "kinova"}),  # missing keys
        packb({**ok, "robot": "kinova", "state": ok["state"][:3]}),  # wrong shape
        packb({**float_img, "robot": "kinova"}),  # wrong dtype
        packb({**nan_state, "robot": "kinova"}),
        packb({**ok, "robot": "ur5"}),  # unknown robot
        packb({**ok}),  # which robot?
        packb({**ok, "robot": "kinova", "extra": 1}),
        huge,
    ]
    for f in frames:
        with connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": "Api-Key k"}) as ws:
            unpackb(ws.recv())  # metadata
            ws.send(f)
            reply = ws.recv(timeout=30)
            assert isinstance(reply, str) and reply.startswith("bad request"), reply
            with pytest.raises(ConnectionClosed):  # then the server closes this session
                ws.recv(timeout=5)
        assert steady.request(good_obs(pol, "yam", 3)).shape == (pol.horizon, 7)
    steady.close()
    with PolicyClient("127.0.0.1", port, robot="kinova", api_key="k") as c:
        assert np.isfinite(c.request(ok)).all()


def test_healthz_api_key_and_one_robot_servers(server, checkpoint: Path) -> None:
    _, port = server
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/healthz")
    assert conn.getresponse().status == 200
    with pytest.raises(PolicyError, match="401"):
        PolicyClient("127.0.0.1", port, robot="kinova", api_key="wrong", connect_timeout_s=2)
    solo = PolicyServer(Policy.load(checkpoint), port=0, robot="kinova")
    p = solo.start_in_thread()
    try:
        with PolicyClient("127.0.0.1", p) as c:  # no robot name needed: the server is the Kinova's
            assert list(c.metadata["robots"]) == ["kinova"]
            assert c.request(good_obs(solo.policy, "kinova")).shape[1] == 11
        with PolicyClient("127.0.0.1", p, robot="yam") as c, pytest.raises(PolicyError, match="only 'kinova'"):
            c.request(good_obs(solo.policy, "yam"))
    finally:
        solo.stop()


def test_policy_checks_observations(checkpoint: Path) -> None:
    pol = Policy.load(checkpoint)
    ok = good_obs(pol, "yam")
    pol.check("yam", ok)
    with pytest.raises(ObservationError, match="cameras"):
        pol.check("yam", {**ok, "images": {"top": ok["images"]["top"]}})
    with pytest.raises(ObservationError, match="uint8"):
        pol.check("yam", {**ok, "images": {k: v[:8] for k, v in ok["images"].items()}})


def test_an_openpi_style_query_with_a_prompt_is_answered_for_that_task(server, checkpoint: Path) -> None:
    """openpi's clients send ``prompt`` with every observation: it is the task instruction of that query."""
    srv, port = server
    obs = good_obs(srv.policy, "yam", 5)
    with connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": "Api-Key k"}) as ws:
        meta = unpackb(ws.recv())
        assert meta["instruction"]["keys"] == ["prompt", "task"] and meta["instruction"]["max_tokens"] == 64
        ws.send(packb({**obs, "robot": "yam", "prompt": "stack the cups"}))
        reply = unpackb(ws.recv(timeout=60))
        assert reply["actions"].shape == (srv.policy.horizon, 7)
        ws.send(packb({**obs, "robot": "yam", "prompt": "stack the cups " * 30}))  # 450 characters, ~100 tokens
        refused = ws.recv(timeout=30)
    assert isinstance(refused, str) and refused.startswith("bad request: the prompt needs up to")
    assert "the model takes 64" in refused
    # The prompt reaches the model as the task text, after the checkpoint's identity and role.
    still = Policy.load(checkpoint, noise_scale=0.0)
    item = still.prepare(Query("yam", {**obs, "prompt": "stack the cups"}))
    assert item["prompt"] == f"{still.robots['yam'].identity} Task: stack the cups"
    with_prompt = still.infer("yam", {**obs, "prompt": "stack the cups"})
    assert np.array_equal(with_prompt, still.infer("yam", {**obs, "task": "stack the cups"}))
    assert np.array_equal(still.infer("yam", obs), still.infer("yam", {**obs, "prompt": still.robots["yam"].task}))
    assert not np.allclose(with_prompt, still.infer("yam", obs), atol=1e-4)  # another task, another chunk
    with pytest.raises(ObservationError, match="'prompt' and 'task' differ"):
        still.check("yam", {**obs, "prompt": "a", "task": "b"})
    with pytest.raises(ObservationError, match="at most 500 characters"):
        still.check("yam", {**obs, "prompt": "x" * 501})
    with pytest.raises(ObservationError, match=r"unexpected keys \['observation/image'\]"):
        still.check("yam", {**obs, "observation/image": 1})


def test_torch_thread_runs_calls_in_order_raises_their_errors_and_nests() -> None:
    from chorus import compute

    names = [compute.run(lambda: threading.current_thread().name) for _ in range(2)]
    assert names == [compute.THREAD_NAME] * 2 and not compute.on_torch_thread()
    assert compute.run(lambda: compute.run(lambda: 7)) == 7  # a call from the thread itself runs inline
    with pytest.raises(ValueError, match="bad"):
        compute.run(lambda: (_ for _ in ()).throw(ValueError("bad")))
    order: list[int] = []
    futures = [compute.executor().submit(order.append, i) for i in range(20)]
    for f in futures:
        f.result(10)
    assert order == list(range(20))
    compute.executor().shutdown()  # the process's thread outlives any one server
    assert compute.run(lambda: 1) == 1


def test_evaluation_loads_and_serves_every_policy_on_the_torch_thread(checkpoint: Path) -> None:
    """Torch work on two threads of one process slows both (benchmarks/torch_thread.py): a policy is
    loaded, and every batch of every server runs, on the one torch thread."""
    from chorus import compute
    from chorus.runtime.evaluate import serve_checkpoints

    seen: dict[str, set[str]] = {"load": set(), "batch": set()}

    def load(path: str) -> Policy:
        seen["load"].add(threading.current_thread().name)
        pol = Policy.load(path)
        infer_batch = pol.infer_batch

        def recorded(queries, **kw):
            seen["batch"].add(threading.current_thread().name)
            return infer_batch(queries, **kw)

        pol.infer_batch = recorded  # type: ignore[method-assign]
        return pol

    ckpts = {"kinova": checkpoint, "yam": checkpoint.parent / "copy"}
    import shutil

    shutil.copytree(checkpoint, ckpts["yam"], dirs_exist_ok=True)  # two checkpoints: two servers
    with serve_checkpoints(ckpts, load) as connect:
        for robot in ("kinova", "yam"):
            with connect(robot) as client:
                pol = Policy.load(checkpoint)
                assert client.infer(good_obs(pol, robot))["actions"].shape == (
                    pol.horizon,
                    11 if robot == "kinova" else 7,
                )
    assert seen == {"load": {compute.THREAD_NAME}, "batch": {compute.THREAD_NAME}}
