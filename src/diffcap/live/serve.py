"""``diffcap serve`` as the command line runs it: the address checked before any model loads, the
checkpoint's streaming pipeline, then the server until Ctrl-C; every refusal an InputError."""

from __future__ import annotations

import asyncio
import logging

from diffcap.errors import InputError
from diffcap.inference.pipeline import Pipeline
from diffcap.live.server import LiveServer, ServerConfig, check_host


def serve(cfg: ServerConfig, checkpoint: str | None = None) -> None:
    """Serve ``checkpoint`` (the shipped model by default), capturing as ``cfg.capture`` says, on
    ``cfg``'s address until interrupted."""
    try:  # before the model loads: a refused address costs nothing
        check_host(cfg.host, cfg.allow_remote)
    except ValueError as e:
        raise InputError("--host", str(e)) from None
    pipe = Pipeline.load(checkpoint, cfg.capture)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    try:
        server = LiveServer(pipe, cfg, model_name=pipe.name)
    except ValueError as e:
        raise InputError("serve", str(e)) from None
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass
    except (OSError, RuntimeError) as e:
        raise InputError(f"{cfg.host}:{cfg.port}", str(e)) from None
