"""The live ports against hostile clients (loopback only, bounded in time): bad JSON of every
kind is one non-fatal error, over-long WebSocket messages are skipped as over-long TCP lines are,
and silent, half-sent or surplus connections are closed; the server keeps serving throughout."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest
import torch
from live_helpers import server_thread

from diffcap.data.recording import Recording
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.live.replay import replay

HELLO = json.dumps({"type": "hello", "version": 1, "role": "subscriber"}).encode() + b"\n"


def _read_messages(sock: socket.socket, seconds: float = 5.0) -> list[dict]:
    """Every message the server sends until it closes the connection or ``seconds`` pass."""
    sock.settimeout(0.2)
    buf, end = b"", time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data = sock.recv(1 << 16)
        except TimeoutError:
            continue
        if not data:
            break
        buf += data
    return [json.loads(line) for line in buf.splitlines() if line.strip()]


def _connect(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=5)


@pytest.mark.parametrize("line", [
    b"[" * 200_000 + b"]" * 200_000,  # nesting beyond Python's recursion limit
    b'{"type": "hello", "version": ' + b"9" * 5000 + b"}",  # more digits than int() converts
    b'{"type": "imu", "t": 1e999999}',
])
def test_bad_json_is_one_non_fatal_error_and_the_connection_goes_on(model, line):
    with server_thread(model) as server, _connect(server.port) as s:
        s.sendall(line + b"\n" + HELLO)
        s.shutdown(socket.SHUT_WR)
        msgs = _read_messages(s)
    errors = [m for m in msgs if m["type"] == "error"]
    assert errors and not any(m["fatal"] for m in errors) and errors[0]["field"] != "server", msgs
    assert any(m["type"] == "hello" for m in msgs)  # the next line was served


def test_half_sent_lines_silent_and_surplus_connections_are_closed(model):
    with server_thread(model, line_timeout_s=0.5, hello_timeout_s=1.0, max_connections=2) as server:
        with _connect(server.port) as half:
            half.sendall(HELLO + b'{"type": "by')  # the second line is never finished
            msgs = _read_messages(half, 3)
        assert msgs[0]["type"] == "hello" and msgs[-1]["type"] == "error" and msgs[-1]["fatal"]
        assert "not finished" in msgs[-1]["problem"]
        with _connect(server.port) as silent:
            msgs = _read_messages(silent, 3)
        assert msgs and msgs[-1]["fatal"] and msgs[-1]["field"] == "hello"
        a, b = _connect(server.port), _connect(server.port)
        a.sendall(HELLO)
        b.sendall(HELLO)
        time.sleep(0.3)
        with _connect(server.port) as third:
            msgs = _read_messages(third, 3)
        assert msgs[-1]["fatal"] and "too many connections" in msgs[-1]["problem"]
        a.close()
        b.close()


def test_an_over_long_websocket_message_is_skipped_not_fatal(model):
    websockets = pytest.importorskip("websockets")

    async def run(port: int) -> list[dict]:
        async with websockets.connect(f"ws://127.0.0.1:{port}", open_timeout=10) as ws:
            await ws.send("x" * (2 << 20))  # 2 MiB: over the 1 MiB message limit
            await ws.send(HELLO[:-1].decode())
            return [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in range(2)]

    with server_thread(model, ws_port=0) as server:
        first, second = asyncio.run(run(server.ws_port))
    assert first["type"] == "error" and not first["fatal"] and "longer than" in first["problem"]
    assert second["type"] == "hello"


def test_after_the_abuse_a_clean_replay_is_exactly_the_offline_stream(model, rec_path):
    rec = Recording.load(rec_path)
    with server_thread(model, line_timeout_s=0.5, hello_timeout_s=0.5) as server:
        for line in (b"[" * 200_000, b'{"type": "imu", "t": ' + b"1" * 5000 + b"}"):
            with _connect(server.port) as s:
                s.sendall(line + b"\n")
                _read_messages(s, 1)
        res = asyncio.run(replay(rec, "127.0.0.1", server.port, speed=None))
    assert res.missing == [] and not res.errors
    offline = Pipeline(model, CaptureConfig(mode="stream")).capture(rec)
    assert torch.allclose(torch.stack([p.local_rot for p in res.poses]), offline.local_rot, atol=1e-4)
