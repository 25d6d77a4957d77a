"""``diffcap serve``: an asyncio server that turns live sensor streams into poses.

Each *source* connection (``hello`` with role "source") gets its own :class:`FrameAligner` and
:class:`StreamingEngine`; its ``pose`` messages go to every *subscriber* connection and, when
its hello asked with ``subscribe: true``, back to the source itself. The model runs in one
worker thread shared by all sources, so the event loop keeps reading and writing meanwhile.

Queues are bounded. A source that sends faster than the model runs stops being read (TCP
back-pressure), so no frame is lost; a subscriber that reads slower than poses come is dropped
(its connection closed with an ``error``; a source only loses its echo) rather than stalling
the others. The server binds a loopback address unless told otherwise: the protocol has no
authentication and no encryption. Optionally it also speaks the same messages over WebSocket
(one JSON message per text frame), for browsers, when the ``websockets`` package is installed.
"""

from __future__ import annotations

import asyncio
import functools
import ipaddress
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from importlib import resources
from itertools import count
from pathlib import PurePath
from urllib.parse import urlsplit

import numpy as np

from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.inference.sliding import latency_frames
from diffcap.inference.streaming import StreamingEngine
from diffcap.live.align import AlignConfig, Frame, FrameAligner
from diffcap.live.protocol import (
    FPS,
    MAX_LINE,
    Bye,
    Hello,
    ImuSample,
    KpSample,
    LineFramer,
    ProtocolError,
    bye_msg,
    encode,
    error_msg,
    hello_msg,
    parse,
    pose_msg,
)
from diffcap.models.two_stage import TwoStageModel

log = logging.getLogger("diffcap.live")
CLOSE_TIMEOUT_S = 5.0
WS_MAX_FRAME = 8 * MAX_LINE
"""Largest WebSocket message read at all; between MAX_LINE and this it is skipped with an error."""
"""Seconds a closing connection may take to write its last messages."""


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    """Address to bind; a non-loopback one needs ``allow_remote``."""
    port: int = 8765
    """TCP port (0: any free port; :attr:`LiveServer.port` tells which)."""
    allow_remote: bool = False
    """Allow binding a non-loopback address (the protocol is unauthenticated, unencrypted)."""
    ws_port: int | None = None
    """Also serve WebSocket on this port (needs the ``websockets`` package); None: off."""
    capture: CaptureConfig = field(default_factory=lambda: CaptureConfig(mode="stream"))
    """How every source is captured (mode "stream"; stride 10 by default: latency 2·stride − 1
    = 19 frames, 0.32 s). A source whose hello says ``use_camera: false`` is captured as
    ``diffcap-no-camera``."""
    subscriber_queue: int = 512
    """Messages buffered per subscriber; beyond that it is too slow and dropped."""
    source_queue: int = 120
    """Aligned frames buffered per source before its socket stops being read."""
    align: AlignConfig = field(default_factory=AlignConfig)
    max_connections: int = 64
    """Connections served at once (sources and subscribers); one more is told so and closed."""
    hello_timeout_s: float = 10.0
    """Seconds a new connection has to send its hello."""
    line_timeout_s: float = 10.0
    """Seconds a line may stay half-sent before the connection is closed."""
    allowed_origins: tuple[str, ...] = ()
    """Web page origins (``scheme://host[:port]``) besides loopback pages that may open the
    WebSocket; any other page a browser has open is refused (HTTP 403), so it can neither read
    the motion stream nor act as a source. Clients that send no Origin (not browsers) pass."""


VIEWER_PATHS = ("/", "/index.html", "/viewer")


def origin_allowed(origin: str | None, extra: tuple[str, ...] = ()) -> bool:
    """Whether a WebSocket upgrade with this ``Origin`` header may connect: none (not a browser),
    a page served from a loopback address over http(s), or one of ``extra``."""
    if origin is None:
        return True
    if origin.rstrip("/") in {o.rstrip("/") for o in extra}:
        return True
    try:
        url = urlsplit(origin)
        host = url.hostname
    except ValueError:
        return False
    return url.scheme in ("http", "https") and host is not None and is_loopback(host)


def _serve_viewer(connection, request, allowed_origins: tuple[str, ...] = ()):
    """Plain HTTP GETs on the WebSocket port: the browser viewer page at ``/`` (anything else
    404); WebSocket upgrades from an allowed origin (:func:`origin_allowed`) pass through to the
    protocol, others get 403."""
    if request.headers.get("Upgrade", "").lower() == "websocket":
        origin = request.headers.get("Origin")
        if not origin_allowed(origin, allowed_origins):
            log.warning("WebSocket from origin %r refused", origin)
            return connection.respond(HTTPStatus.FORBIDDEN, "origin not allowed\n")
        return None
    path = request.path.split("?", 1)[0]
    if path not in VIEWER_PATHS:
        return connection.respond(HTTPStatus.NOT_FOUND, "not found: the viewer is at /\n")
    page = resources.files("diffcap.live").joinpath("viewer.html").read_text(encoding="utf-8")
    response = connection.respond(HTTPStatus.OK, page)
    del response.headers["Content-Type"]
    response.headers["Content-Type"] = "text/html; charset=utf-8"
    response.headers["Cache-Control"] = "no-store"
    return response


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_host(host: str, allow_remote: bool) -> None:
    """Refuse a non-loopback bind address unless ``allow_remote`` (raises ValueError)."""
    if not allow_remote and not is_loopback(host):
        raise ValueError(f"{host!r} is not a loopback address and the live protocol has no "
                         "authentication or encryption; pass --allow-remote to serve on it")


class _Client:
    """One connection: its messages in, a bounded outbox out (written by one task)."""

    def __init__(self, cid: int, peer: str, send: Callable[[bytes], Awaitable[None]],
                 shutdown: Callable[[], Awaitable[None]], size: int):
        self.id, self.peer, self.size = cid, peer, size
        self.hello: Hello | None = None
        self.subscribed = False
        self.closing = False
        self._send, self._shutdown = send, shutdown
        # Bounded by ``put``, not by the queue, so that the closing sentinel always fits.
        self._out: asyncio.Queue[bytes | None] = asyncio.Queue()
        self.writer = asyncio.create_task(self._write())

    def put(self, msg: dict | bytes) -> bool:
        """Queue a message (ignored once closing); False, nothing queued, when the outbox is full."""
        if self.closing:
            return True
        if self._out.qsize() >= self.size:
            return False
        self._out.put_nowait(msg if isinstance(msg, bytes) else encode(msg))
        return True

    def too_slow(self) -> None:
        """Stop the poses of a reader that cannot keep up; a pure subscriber is disconnected."""
        self.subscribed = False
        while not self._out.empty():
            self._out.get_nowait()
        fatal = self.hello is None or self.hello.role == "subscriber"
        self.put(error_msg("subscribe", f"too slow: more than {self.size} messages queued; "
                           + ("disconnected" if fatal else "poses no longer echoed"), fatal=fatal))
        if fatal:
            self.close()
        log.warning("client %d (%s) too slow: %s", self.id, self.peer, "dropped" if fatal else "echo off")

    def close(self) -> None:
        """Close the connection once the queued messages are written."""
        if not self.closing:
            self.closing, self.subscribed = True, False
            self._out.put_nowait(None)

    async def _write(self) -> None:
        try:
            while (data := await self._out.get()) is not None:
                await self._send(data)
        except Exception as e:  # the peer went away (TCP reset, WebSocket closed): stop writing
            log.debug("client %d: write failed: %s", self.id, e)
        finally:
            await self._shutdown()  # also ends the reading side of the connection


class _Session:
    """A source: aligner -> bounded frame queue -> streaming engine (worker thread) -> poses."""

    def __init__(self, server: LiveServer, client: _Client, hello: Hello, engine: StreamingEngine):
        self.server, self.client, self.engine = server, client, engine
        self.aligner = FrameAligner(server.cfg.align, use_camera=hello.use_camera)
        self.frames: asyncio.Queue[Frame | None] = asyncio.Queue(maxsize=server.cfg.source_queue)
        self.pending: dict[int, tuple[float, float]] = {}  # frame -> (time, confidence)
        self.poses = 0
        self.task = asyncio.create_task(self._work())

    async def feed(self, frames: list[Frame]) -> None:
        for f in frames:
            await self.frames.put(f)

    async def end(self) -> None:
        """End of the source's stream: the last frames, a flush, then all poses are out."""
        if not self.task.done():
            await self.feed(self.aligner.finish())
            await self.frames.put(None)
        await self.task

    async def _work(self) -> None:
        loop = asyncio.get_running_loop()
        run = self.server.executor
        try:
            while (f := await self.frames.get()) is not None:
                self.pending[f.index] = (f.time, f.confidence)
                cap = await loop.run_in_executor(run, self.engine.push, f.ori, f.acc, f.valid, f.kp)
                self._publish(cap)
            self._publish(await loop.run_in_executor(run, self.engine.flush))
        except Exception as e:  # a model failure ends this source, never the server
            log.exception("source %d: streaming engine failed", self.client.id)
            self.client.put(error_msg("server", f"streaming engine failed: {e}", fatal=True))
            self.client.close()
            while await self.frames.get() is not None:  # keep the reader unblocked until end()
                pass

    def _publish(self, cap) -> None:
        if cap is None:
            return
        for i in range(cap.local_rot.shape[0]):
            k = cap.first_frame + i
            t, conf = self.pending.pop(k)
            self.server.publish(self.client, dict(source=self.client.id, frame=k, timestamp=t,
                                                  local_rot=cap.local_rot[i], trans=cap.trans[i],
                                                  joints=cap.joints[i], confidence=conf))
            self.poses += 1


class LiveServer:
    """``await start()``, then ``port``; ``await stop()`` ends every connection."""

    def __init__(self, model: TwoStageModel | Pipeline, config: ServerConfig | None = None,
                 model_name: str = ""):
        """``model``: a DiffCap model, or a :class:`Pipeline` (its config then replaces
        ``config.capture``). Settings are checked now, not at a source's hello."""
        self.cfg = config or ServerConfig()
        check_host(self.cfg.host, self.cfg.allow_remote)
        if isinstance(model, Pipeline):
            self.pipeline = model
        else:
            if not isinstance(model, TwoStageModel):
                raise ValueError(f"live capture needs a DiffCap two-stage model, got {type(model).__name__}")
            self.pipeline = Pipeline(model, self.cfg.capture, name=model_name)
        if self.pipeline.config.mode != "stream":
            raise ValueError(f"live capture runs mode 'stream', not {self.pipeline.config.mode!r}")
        if not isinstance(self.pipeline.model, TwoStageModel):
            raise ValueError("live capture needs a DiffCap two-stage model, not a baseline")
        self.model = self.pipeline.model.eval()
        self.stride = self.pipeline.config.stride
        # Clients learn the model's name, never a path on this machine.
        self.model_name = PurePath(model_name or self.pipeline.name).name
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="diffcap-model")
        self.clients: dict[int, _Client] = {}
        self.sessions: dict[int, _Session] = {}
        self._ids = count(1)
        self._tcp: asyncio.Server | None = None
        self._ws = None
        self._handlers: set[asyncio.Task] = set()
        self._stopping = False
        self.port: int | None = None
        self.ws_port: int | None = None

    async def start(self) -> None:
        self._tcp = await asyncio.start_server(self._on_tcp, self.cfg.host, self.cfg.port)
        self.port = self._tcp.sockets[0].getsockname()[1]
        log.info("serving on %s:%d (stride %d, %s path)", self.cfg.host, self.port, self.stride,
                 self.pipeline.config.path)
        if self.cfg.ws_port is not None:
            try:
                import websockets
            except ImportError:
                await self.stop()
                raise RuntimeError("WebSocket needs the 'websockets' package") from None
            viewer = functools.partial(_serve_viewer, allowed_origins=self.cfg.allowed_origins)
            self._ws = await websockets.serve(self._on_ws, self.cfg.host, self.cfg.ws_port,
                                              max_size=WS_MAX_FRAME, process_request=viewer)
            self.ws_port = next(iter(self._ws.sockets)).getsockname()[1]
            log.info("WebSocket on %s:%d", self.cfg.host, self.ws_port)

    async def serve_forever(self) -> None:
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.stop()

    async def stop(self) -> None:
        self._stopping = True
        for srv in (self._tcp, self._ws):
            if srv is not None:
                srv.close()
        for t in list(self._handlers):
            t.cancel()
        await asyncio.gather(*self._handlers, return_exceptions=True)
        for srv in (self._tcp, self._ws):
            if srv is not None:
                await srv.wait_closed()
        self._tcp = self._ws = None
        self.executor.shutdown(wait=False)

    # -- connections ---------------------------------------------------------------------

    async def _on_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        async def send(data: bytes) -> None:
            writer.write(data)
            await writer.drain()

        async def shutdown() -> None:
            writer.close()

        async def lines() -> AsyncIterator[bytes | ProtocolError]:
            framer = LineFramer()
            while True:
                # A subscriber may stay silent for good; a line once begun must be finished.
                wait = self.cfg.line_timeout_s if framer.buf else None
                try:
                    data = await asyncio.wait_for(reader.read(1 << 16), wait)
                except asyncio.TimeoutError:
                    yield ProtocolError("message", f"line not finished within {wait:g} s", fatal=True)
                    return
                if not data:
                    return
                for line in framer.feed(data):
                    yield line

        peer = writer.get_extra_info("peername")
        try:
            await self._serve(f"{peer[0]}:{peer[1]}" if peer else "?", send, shutdown, lines())
        except asyncio.CancelledError:
            pass  # stop(): asyncio's stream callback would log a cancelled handler as an error
        finally:
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass

    async def _on_ws(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        async def send(data: bytes) -> None:
            await ws.send(data[:-1].decode())

        async def lines() -> AsyncIterator[bytes | ProtocolError]:
            try:
                async for m in ws:
                    m = m.encode() if isinstance(m, str) else m
                    # Skipped with an error, as an over-long TCP line is; the connection goes on.
                    yield m if len(m) <= MAX_LINE else ProtocolError(
                        "message", f"message longer than {MAX_LINE} bytes (skipped)")
            except ConnectionClosed:
                return

        await self._serve(f"ws {ws.remote_address}", send, ws.close, lines())

    def _no_hello(self, c: _Client) -> None:
        log.warning("client %d (%s): no hello within %g s, closed", c.id, c.peer, self.cfg.hello_timeout_s)
        c.put(error_msg("hello", f"no hello within {self.cfg.hello_timeout_s:g} s", fatal=True))
        c.close()

    async def _serve(self, peer: str, send, shutdown, lines: AsyncIterator[bytes | ProtocolError]) -> None:
        task = asyncio.current_task()
        self._handlers.add(task)  # type: ignore[arg-type]
        c = _Client(next(self._ids), peer, send, shutdown, self.cfg.subscriber_queue)
        if len(self.clients) >= self.cfg.max_connections:
            log.warning("client from %s refused: %d connections already", peer, len(self.clients))
            limit = self.cfg.max_connections
            c.put(error_msg("server", f"too many connections (at most {limit})", fatal=True))
            c.close()
            await asyncio.wait_for(c.writer, CLOSE_TIMEOUT_S)
            self._handlers.discard(task)  # type: ignore[arg-type]
            return
        self.clients[c.id] = c
        log.info("client %d connected from %s", c.id, peer)
        hello_due = asyncio.get_running_loop().call_later(
            self.cfg.hello_timeout_s, lambda: c.hello is None and self._no_hello(c))
        try:
            async for line in lines:
                if c.closing:
                    break
                try:
                    if isinstance(line, ProtocolError):
                        raise line
                    await self._on_message(c, parse(line))
                except ProtocolError as e:
                    c.put(error_msg(e.field, e.problem, e.fatal))
                    if e.fatal:
                        c.close()
        except (ConnectionError, OSError):
            pass
        except Exception as e:  # a bug in handling one client never takes the server down
            log.exception("client %d: internal error", c.id)
            c.put(error_msg("server", f"internal error: {e}", fatal=True))
            c.close()
        finally:
            hello_due.cancel()
            c.subscribed = False
            session = self.sessions.pop(c.id, None)
            if session is not None and self._stopping:
                session.task.cancel()
            elif session is not None:  # a source gone without bye: its last poses still go out
                await session.end()
            c.close()
            try:  # a peer that stopped reading must not hold the handler forever
                await asyncio.wait_for(c.writer, CLOSE_TIMEOUT_S)
            except asyncio.TimeoutError:
                pass
            self.clients.pop(c.id, None)
            self._handlers.discard(task)  # type: ignore[arg-type]
            log.info("client %d gone", c.id)

    async def _on_message(self, c: _Client, msg) -> None:
        if isinstance(msg, Hello):
            await self._on_hello(c, msg)
        elif c.hello is None:
            raise ProtocolError("type", "the first message must be 'hello'")
        elif isinstance(msg, Bye):
            session = self.sessions.pop(c.id, None)
            if session is not None:
                await session.end()
            c.put(bye_msg(frames=session.aligner.next, poses=session.poses, late=session.aligner.late)
                  if session is not None else bye_msg())
            c.close()
        elif c.hello.role != "source":
            kind = "imu" if isinstance(msg, ImuSample) else "kp"
            raise ProtocolError("type", f"a subscriber only receives; '{kind}' needs role source")
        elif isinstance(msg, ImuSample):
            s = self.sessions[c.id]
            await s.feed(s.aligner.add_imu(msg))
        elif isinstance(msg, KpSample):
            s = self.sessions[c.id]
            if s.aligner.use_camera:  # IMU-only: keypoints neither used nor reported as confidence
                await s.feed(s.aligner.add_kp(msg))

    async def _on_hello(self, c: _Client, h: Hello) -> None:
        if c.hello is not None:
            raise ProtocolError("type", "hello was already received on this connection")
        info = dict(model=self.model_name, fps=FPS, stride=self.stride, window=self.model.config.window,
                    latency_frames=latency_frames(self.stride, self.pipeline.config.smooth))
        if h.role == "subscriber":
            c.hello, c.subscribed = h, True
            c.put(hello_msg("server", client=c.id, sources=sorted(self.sessions), **info))
            return
        K = h.K if h.K is not None else np.eye(3)
        loop = asyncio.get_running_loop()
        # Built in the worker thread: the fast path exports an ONNX graph, seconds of work.
        engine = await loop.run_in_executor(self.executor, lambda: self.pipeline.stream(
            K, h.cam_R, h.cam_t, fps=FPS, rest_offsets=h.rest_offsets, use_camera=h.use_camera))
        c.hello, c.subscribed = h, h.subscribe
        self.sessions[c.id] = _Session(self, c, h, engine)
        c.put(hello_msg("server", client=c.id, source=c.id, **info))
        log.info("source %d (%s) started%s", c.id, h.name or c.peer, "" if h.use_camera else ", IMU only")

    def publish(self, source: _Client, pose: dict) -> None:
        """Queue one pose for every subscriber and for its source if it subscribed."""
        cache: dict[bool, bytes] = {}
        for c in list(self.clients.values()):
            if not c.subscribed or c.closing or (c.hello.role == "source" and c is not source):  # type: ignore[union-attr]
                continue
            want = c.hello.joints  # type: ignore[union-attr]
            if want not in cache:
                cache[want] = encode(pose_msg(**{**pose, "joints": pose["joints"] if want else None}))
            if not c.put(cache[want]):
                c.too_slow()
