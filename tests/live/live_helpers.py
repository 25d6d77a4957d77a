"""Shared pieces of the live tests: a tiny untrained checkpoint, a Recording, a server thread."""

from __future__ import annotations

import asyncio
import threading
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.inference.pipeline import CaptureConfig
from diffcap.live.server import LiveServer, ServerConfig
from diffcap.models.baselines import load_method
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel


@pytest.fixture(scope="package")
def ckpt(tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny"))
    return save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture(scope="package")
def model(ckpt):
    return load_method(ckpt)


@pytest.fixture(scope="package")
def rec_path(tmp_path_factory) -> Path:
    rec = synthesize_recording(procedural_walk(seconds=2), "clean", seed=0)
    return rec.save(tmp_path_factory.mktemp("rec") / "walk.npz")


@contextmanager
def server_thread(model, stride: int = 10, body: str | None = None, **cfg):
    """A LiveServer on an ephemeral loopback port, its event loop in a background thread
    (``body``: its CaptureConfig body, None: the default, estimated)."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    capture = CaptureConfig(mode="stream", stride=stride, **({} if body is None else {"body": body}))
    server = LiveServer(model, ServerConfig(port=0, capture=capture, **cfg), model_name="tiny")
    asyncio.run_coroutine_threadsafe(server.start(), loop).result(10)
    try:
        yield server
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


