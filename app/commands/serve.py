"""`nova-uad serve`: load once, serve until Ctrl-C."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

from app.config import Config
from app.errors import UserError


def serve_command(cfg: Config, args) -> int:
    from app.remote.serving_checks import check_serving

    if cfg.policy.remote:
        cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, remote=None))  # this is the host
    address = args.bind or cfg.remote.bind
    token = os.environ.get(cfg.remote.token_env) or None
    try:
        check_serving(cfg, address, token)  # before the policy load, which takes minutes on a real checkpoint
    except UserError as exc:
        raise UserError(f"serve: {exc}") from None
    from app.policy.loading import load_policy
    from app.remote.server import start_server
    from app.runtime.session import build_engine

    loaded = load_policy(cfg.policy)
    engine, parameters = build_engine(cfg, loaded)
    try:
        server, port = start_server(cfg, engine, args.bind)
    except (OSError, RuntimeError) as exc:
        engine.close()
        raise UserError(f"serve: {exc}") from None
    host = address.rsplit(":", 1)[0]
    auth = "token required" if token else f"no token (set {cfg.remote.token_env})"
    tls = "TLS" if cfg.remote.tls_cert and cfg.remote.tls_key else "no TLS"
    print(f"serving {cfg.policy.checkpoint_dir} ({parameters['mode']}, U={parameters.get('num_urgent')}) on "
          f"{host}:{port}, {auth}, {tls}", flush=True)  # fmt: skip
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    server.stop(grace=2).wait()
    engine.close()
    print("server stopped", flush=True)
    return 0
