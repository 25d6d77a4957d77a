"""The live server end to end: replayed sensors in, the offline capture's poses out."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import numpy as np
import pytest
import torch
from live_helpers import server_thread

from diffcap.cli import build_parser, main
from diffcap.data.recording import Recording
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.inference.smoothing import SMOOTH_FRAMES
from diffcap.live.protocol import VERSION, Hello, encode, imu_msg, kp_msg
from diffcap.live.replay import replay, source_hello
from diffcap.live.server import LiveServer, ServerConfig, _Client, check_host


class LineClient:
    """A blocking test client speaking JSON lines."""

    def __init__(self, port: int, timeout: float = 10.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.file = self.sock.makefile("rb")

    def send(self, msg: dict | bytes) -> None:
        self.sock.sendall(msg if isinstance(msg, bytes) else encode(msg))

    def recv(self) -> dict | None:
        line = self.file.readline()
        return json.loads(line) if line else None

    def until(self, kind: str) -> list[dict]:
        """Every message up to and including the first of type ``kind``."""
        out = []
        while (m := self.recv()) is not None:
            out.append(m)
            if m["type"] == kind:
                return out
        raise AssertionError(f"connection closed before {kind!r}; got {[m['type'] for m in out]}")

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def capture(model, rec, method="diffcap", **settings):
    """Offline capture through the one pipeline (``settings``: :class:`CaptureConfig` fields)."""
    return Pipeline(model, CaptureConfig(method=method, **settings)).capture(rec)


def test_replay_cli_equals_offline_window_capture(model, ckpt, rec_path, tmp_path, capsys):
    out = tmp_path / "poses.npz"
    # Both on the skeleton the source sent (the estimated body the stream builds causally, the
    # offline capture from the whole sequence: tests/inference/test_body_estimate.py).
    with server_thread(model, stride=10, body="recording") as server:
        rc = main(["replay", str(rec_path), "--server", f"127.0.0.1:{server.port}", "--speed", "max",
                   "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rec = Recording.load(rec_path)
    offline = capture(model, rec, stride=10, mode="window", body="recording")
    with np.load(out) as z:
        assert str(z["format"]) == "diffcap-capture" and int(z["version"]) == 1 and float(z["fps"]) == 60
        assert z["local_rot"].shape == (rec.num_frames, 24, 3, 3)
        assert np.allclose(z["local_rot"], offline.local_rot.numpy(), atol=1e-4)
        assert np.abs(z["joints"] - offline.joints.numpy()).max() < 1e-4  # metres
        assert np.allclose(z["trans"], offline.trans.numpy(), atol=1e-4)
        assert np.allclose(z["timestamp"], np.arange(rec.num_frames) / 60)
        meta = json.loads(str(z["meta"]))
    assert meta["mode"] == "live-replay" and meta["stride"] == 10 and meta["missing_frames"] == []
    assert f"{rec.num_frames}/{rec.num_frames} poses back" in capsys.readouterr().out


def test_capture_mode_stream_reproduces_a_live_replay(model, ckpt, rec_path, tmp_path, capsys):
    """``diffcap capture --mode stream`` with its defaults is what ``diffcap serve`` with its
    defaults sends back for the same Recording, rotation by rotation."""
    live, offline = tmp_path / "live.npz", tmp_path / "offline.npz"
    from diffcap.live.server import ServerConfig

    assert ServerConfig().capture.mode == "stream" and ServerConfig().capture.stride is None  # defaults
    with server_thread(model) as server:
        assert main(["replay", str(rec_path), "--server", f"127.0.0.1:{server.port}", "--speed", "max",
                     "--out", str(live)]) == 0, capsys.readouterr().err
    assert main(["capture", "--inputs", str(rec_path), "--checkpoint", str(ckpt), "--mode", "stream",
                 "--out", str(offline)]) == 0, capsys.readouterr().err
    with np.load(live) as a, np.load(offline) as b:
        assert a["local_rot"].shape == b["local_rot"].shape
        assert np.abs(a["local_rot"] - b["local_rot"]).max() < 1e-4
        assert np.abs(a["joints"] - b["joints"]).max() < 1e-4  # metres
        meta = json.loads(str(b["meta"]))
    assert meta["mode"] == "stream" and meta["stride"] == 10 == server.stride


def test_malformed_messages_get_one_error_each_and_the_stream_goes_on(model, rec_path):
    rec = Recording.load(rec_path)
    n = 60  # one window: the first poses
    with server_thread(model) as server:
        good = [(imu_msg(t / 60, rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t]),
                 kp_msg(t / 60, rec.kp2d[t])) for t in range(n)]
        c = LineClient(server.port)
        c.send(good[0][0])  # before hello
        err = c.recv()
        assert err["field"] == "type" and "first message must be 'hello'" in err["problem"]
        c.send(source_hello(rec, name="bad-client"))
        hello = c.recv()
        assert hello["type"] == "hello" and hello["role"] == "server"
        assert hello["latency_frames"] == 19 + SMOOTH_FRAMES
        nan_acc = json.loads(encode(good[0][0]))
        nan_acc["sensors"][4]["acc"][1] = float("nan")
        bad = [
            (b"{oops\n", "message", "bad JSON"),
            (b'{"type": "teleport"}\n', "type", "unknown message type"),
            (json.dumps({**good[0][1], "kp": good[0][1]["kp"][:30]}).encode() + b"\n", "kp", "33"),
            (json.dumps(nan_acc).encode() + b"\n", "sensors[4].acc", "NaN"),
            (b"x" * (1 << 21) + b"\n", "message", "longer than"),
        ]
        for t, (i, k) in enumerate(good):
            c.send(i)
            c.send(k)
            if t < len(bad):  # interleaved with good traffic: each gets exactly one reply
                line, field, problem = bad[t]
                c.send(line)
                err = c.recv()
                assert err["type"] == "error" and err["field"] == field and problem in err["problem"], err
                assert err["fatal"] is False
        c.send({"type": "bye"})
        msgs = c.until("bye")
        c.close()
        poses = [m for m in msgs if m["type"] == "pose"]
        assert [m["type"] for m in msgs if m["type"] != "pose"] == ["bye"]
        assert [p["frame"] for p in poses] == list(range(n)) and msgs[-1]["poses"] == n
        # A wrong version is refused and the connection closed; other clients are unaffected.
        c = LineClient(server.port)
        c.send({**source_hello(rec), "version": VERSION + 1})
        err = c.recv()
        assert err["type"] == "error" and err["field"] == "version" and err["fatal"] is True
        assert c.recv() is None
        c.close()
        res = asyncio.run(replay(rec, "127.0.0.1", server.port, speed=None))
        assert res.missing == [] and not res.errors


def test_two_subscribers_both_receive_all_poses(model, rec_path):
    rec = Recording.load(rec_path)
    with server_thread(model) as server:
        subs = [LineClient(server.port) for _ in range(2)]
        for i, s in enumerate(subs):
            s.send({"type": "hello", "version": VERSION, "role": "subscriber", "joints": i == 0})
            assert s.recv()["role"] == "server"
        got: list[list[dict]] = [[], []]

        def read(i: int) -> None:
            while len(got[i]) < rec.num_frames and (m := subs[i].recv()) is not None:
                got[i].append(m)

        readers = [threading.Thread(target=read, args=(i,)) for i in range(2)]
        for r in readers:
            r.start()
        res = asyncio.run(replay(rec, "127.0.0.1", server.port, speed=None))
        for r in readers:
            r.join(20)
        for s in subs:
            s.close()
    assert len(res.poses) == rec.num_frames
    for i in range(2):
        assert [m["frame"] for m in got[i]] == list(range(rec.num_frames))
        assert ("joints" in got[i][0]) == (i == 0)  # each subscriber's own choice
    assert got[0][17]["local_rot"] == got[1][17]["local_rot"]
    assert np.allclose(got[0][17]["joints"], res.poses[17].joints.numpy(), atol=1e-6)


def test_a_source_gone_without_bye_still_flushes_to_subscribers(model, rec_path):
    rec = Recording.load(rec_path)
    n = 70
    with server_thread(model) as server:
        sub = LineClient(server.port)
        sub.send({"type": "hello", "version": VERSION, "role": "subscriber"})
        assert sub.recv()["role"] == "server"
        src = LineClient(server.port)
        src.send({**source_hello(rec), "subscribe": False})
        assert src.recv()["role"] == "server"
        for t in range(n):
            src.send(imu_msg(t / 60, rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t]))
            src.send(kp_msg(t / 60, rec.kp2d[t]))
        src.close()  # no bye: a crashed or unplugged source
        frames = [sub.recv()["frame"] for _ in range(n)]
        sub.close()
    assert frames == list(range(n))


def test_a_slow_subscriber_is_dropped_without_blocking_the_others(model):
    async def run() -> tuple[list[bytes], _Client, _Client]:
        server = LiveServer(model, ServerConfig(port=0, subscriber_queue=3))
        received: list[bytes] = []

        async def fast(data: bytes) -> None:
            received.append(data)

        async def stuck(data: bytes) -> None:
            await asyncio.Event().wait()  # a reader that never reads

        async def shutdown() -> None:
            pass

        slow, quick = _Client(1, "slow", stuck, shutdown, 3), _Client(2, "fast", fast, shutdown, 3)
        for c in (slow, quick):
            c.hello, c.subscribed = Hello(role="subscriber"), True
            server.clients[c.id] = c
        source = _Client(3, "source", fast, shutdown, 3)
        source.hello = Hello(role="source")  # not subscribed: poses only go to the two
        pose = dict(source=3, frame=0, timestamp=0.0, local_rot=torch.eye(3).expand(24, 3, 3),
                    trans=torch.zeros(3), joints=torch.zeros(24, 3), confidence=1.0)
        for k in range(10):
            server.publish(source, {**pose, "frame": k})
            await asyncio.sleep(0)  # the fast writer drains its outbox
        for c in (slow, quick, source):
            c.writer.cancel()
        server.executor.shutdown()
        return received, slow, quick

    received, slow, quick = asyncio.run(run())
    assert [json.loads(m)["frame"] for m in received] == list(range(10))
    assert slow.closing and not slow.subscribed and quick.subscribed


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::", "example.com"])
def test_non_loopback_host_is_refused_unless_asked(model, host, capsys):
    with pytest.raises(ValueError, match="allow-remote"):
        check_host(host, allow_remote=False)
    check_host(host, allow_remote=True)
    with pytest.raises(ValueError, match="loopback"):
        LiveServer(model, ServerConfig(host=host, port=0))
    # The command line refuses before it loads any model (this checkpoint does not exist).
    assert main(["serve", "--host", host, "--checkpoint", "/nonexistent"]) == 2
    err = capsys.readouterr().err
    assert "--allow-remote" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_serve_refuses_a_bad_stride_at_startup(ckpt, capsys):
    assert main(["serve", "--checkpoint", str(ckpt), "--stride", "31", "--port", "0"]) == 2
    assert "stride must be in [1, 30]" in capsys.readouterr().err


def test_serve_defaults_to_loopback():
    a = build_parser().parse_args(["serve"])
    assert (a.host, a.port, a.allow_remote, a.stride, a.path) == ("127.0.0.1", 8765, False, 10, "eager")
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        check_host(host, allow_remote=False)


def test_websocket_subscriber_receives_the_poses_of_a_tcp_source(model, rec_path):
    websockets = pytest.importorskip("websockets")
    rec = Recording.load(rec_path)

    async def run() -> tuple[dict, dict, list[dict], list]:
        server = LiveServer(model, ServerConfig(port=0, ws_port=0))
        await server.start()
        try:
            async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}") as ws:
                await ws.send(json.dumps({"type": "hello", "version": VERSION, "role": "subscriber"}))
                hello = json.loads(await ws.recv())
                await ws.send("{bad")
                err = json.loads(await ws.recv())
                res = await replay(rec, "127.0.0.1", server.port, speed=None)
                poses = [json.loads(await ws.recv()) for _ in range(rec.num_frames)]
                return hello, err, poses, res.poses
        finally:
            await server.stop()

    hello, err, poses, tcp = asyncio.run(run())
    assert hello["role"] == "server" and err["field"] == "message" and "bad JSON" in err["problem"]
    assert [p["frame"] for p in poses] == list(range(rec.num_frames))
    assert np.allclose(poses[-1]["joints"], tcp[-1].joints.numpy(), atol=1e-6)


def _fuzz_packets(rec: Recording, n: int, seed: int) -> list[bytes]:
    """Random garbage, random JSON, and valid messages with random mutations (wrong types,
    NaN, huge numbers, missing keys, wrong sensor counts, timestamps back in time or far ahead)."""
    rng = np.random.default_rng(seed)
    leaves = [None, "NaN", float("nan"), 1e308, -1, 0, "x", [], {}, [1, 2], True, [[1, 2, 3]] * 3]
    packets = []

    def mutate(x):
        if isinstance(x, dict) and x and rng.random() < 0.8:
            k = list(x)[rng.integers(len(x))]
            if rng.random() < 0.3:
                return {kk: v for kk, v in x.items() if kk != k}
            return {**x, k: mutate(x[k])}
        if isinstance(x, list) and x and rng.random() < 0.8:
            i = int(rng.integers(len(x)))
            if rng.random() < 0.2:
                return x[:i] + x[i + 1:]  # one element short: a wrong sensor or keypoint count
            return x[:i] + [mutate(x[i])] + x[i + 1:]
        return leaves[rng.integers(len(leaves))]

    for _ in range(n):
        t = int(rng.integers(rec.num_frames))
        r = rng.random()
        if r < 0.2:
            packets.append(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes() + b"\n")
        elif r < 0.3:
            packets.append(json.dumps({"type": str(rng.choice(["imu", "kp", "pose", "?"])),
                                       "timestamp": float(rng.normal(0, 1e3))}).encode() + b"\n")
        else:
            ts = t / 60 + float(rng.choice([0, -5, 1e6]))  # in order, back in time, far ahead
            good = (imu_msg(ts, rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t]) if r < 0.65
                    else kp_msg(ts, rec.kp2d[t]))
            packets.append(json.dumps(mutate(json.loads(encode(good))), allow_nan=True).encode() + b"\n")
    return packets


def test_fuzz_thousands_of_random_packets_then_the_server_still_answers_correctly(model, rec_path):
    rec = Recording.load(rec_path)
    with server_thread(model) as server:
        replies, reconnects = [], 0
        reader_done = threading.Event()

        def read(client) -> None:
            try:
                while (m := client.recv()) is not None:
                    replies.append(m)
                    if m["type"] == "bye":
                        break
            except OSError:
                pass  # reset by the server after a fatal error
            finally:
                reader_done.set()

        def connect() -> LineClient:
            client = LineClient(server.port, timeout=120)
            client.send(source_hello(rec, name="fuzzer"))
            assert client.recv()["role"] == "server"
            reader_done.clear()
            threading.Thread(target=read, args=(client,), daemon=True).start()
            return client

        c = connect()
        for p in _fuzz_packets(rec, 3000, seed=0):
            if reader_done.is_set():  # closed after a fatal error (a bad hello): come back
                reconnects += 1
                c.close()
                c = connect()
            try:
                c.sock.sendall(p)
            except OSError:
                reader_done.wait(10)
        time.sleep(0.5)  # the last packets are answered (or a last fatal error closes it)
        if reader_done.is_set():
            c.close()
            c = connect()
        c.send({"type": "bye"})  # the server answers everything, then its own bye
        assert reader_done.wait(120), "the server stopped answering"
        c.close()
        assert replies[-1]["type"] == "bye"
        c = LineClient(server.port)
        c.send(source_hello(rec, name="vanishing"))
        c.sock.sendall(b'{"type": "imu", "timestamp": 0.5, "sens')  # and vanish mid-message
        c.close()
        # Every reply was a well-formed protocol message; the bad input got errors with a field.
        assert replies and all(isinstance(m, dict) and "type" in m for m in replies)
        errors = [m for m in replies if m["type"] == "error"]
        assert len(errors) > 1000 and all(m["field"] and m["problem"] for m in errors)
        assert not [m for m in errors if m["field"] == "server"]  # no internal error, ever
        fatal = [m for m in errors if m["fatal"]]
        assert len(fatal) <= reconnects + 1 and all(m["field"] == "version" for m in fatal)
        # Afterwards a clean client streams the Recording and gets exactly the offline result.
        res = asyncio.run(replay(rec, "127.0.0.1", server.port, speed=None))
    assert res.missing == [] and not res.errors
    offline = capture(model, rec, stride=10, mode="window")
    local = torch.stack([p.local_rot for p in res.poses])
    assert torch.allclose(local, offline.local_rot, atol=1e-4)


def test_origin_allow_list_of_the_websocket_port():
    from diffcap.live.server import origin_allowed

    assert origin_allowed(None)  # not a browser: no Origin header
    for ok in ("http://127.0.0.1:8766", "http://localhost:8766", "https://[::1]:9000", "http://127.0.0.2"):
        assert origin_allowed(ok), ok
    for bad in ("https://evil.example", "http://127.0.0.1.evil.example", "null", "file://", "ws://localhost",
                "http://[zz", "http://192.168.1.5:8766"):
        assert not origin_allowed(bad), bad
    assert origin_allowed("https://dash.example/", ("https://dash.example",))


def test_websocket_refuses_pages_of_other_origins_and_serves_loopback_ones(model):
    websockets = pytest.importorskip("websockets")
    from websockets.exceptions import InvalidStatus

    async def hello(origin):
        url = f"ws://127.0.0.1:{server.ws_port}"
        async with websockets.connect(url, origin=origin, open_timeout=10) as ws:
            await ws.send(json.dumps({"type": "hello", "version": 1, "role": "subscriber"}))
            return json.loads(await asyncio.wait_for(ws.recv(), 10))

    with server_thread(model, ws_port=0) as server:
        with pytest.raises(InvalidStatus) as e:
            asyncio.run(hello("https://evil.example"))
        assert e.value.response.status_code == 403
        reply = asyncio.run(hello(f"http://localhost:{server.ws_port}"))
        assert reply["type"] == "hello" and "/" not in reply["model"]  # a name, no server path
        assert asyncio.run(hello(None))["type"] == "hello"
