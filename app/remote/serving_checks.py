"""What `nova-uad serve` refuses before it loads anything: import-light, so that a refusal is immediate.

:func:`check_serving` refuses, in one line, what would serve less safely than it looks: a TLS
certificate without its key (or the reverse), a non-loopback bind without both TLS and a token, and
the placeholder token shipped in ``deploy/inference-host/nova-uad.env``. The client side's counterpart is
:func:`check_dialing`: a non-loopback address without TLS.
"""

from __future__ import annotations

import ipaddress

from app.config import Config
from app.errors import UserError

PLACEHOLDER_TOKEN = "replace-with-a-long-random-token"  # deploy/inference-host/nova-uad.env as shipped


def is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to, not known to be loopback


def check_serving(cfg: Config, address: str, token: str | None) -> None:
    """Refuse, in one line, settings under which serving would be less safe than it looks."""
    r = cfg.remote
    if bool(r.tls_cert) != bool(r.tls_key):
        have, lack = ("remote.tls_cert", "remote.tls_key") if r.tls_cert else ("remote.tls_key", "remote.tls_cert")
        raise UserError(f"{have} is set without {lack}: TLS needs both, and serving plaintext instead is refused")
    if token == PLACEHOLDER_TOKEN:
        raise UserError(f"{r.token_env} is the placeholder token shipped in deploy/inference-host/nova-uad.env; "
                        "set a long random one (e.g. `openssl rand -hex 32`) on both hosts")  # fmt: skip
    if not is_loopback(address):
        missing = [what for what, ok in (("TLS (remote.tls_cert and remote.tls_key)", r.tls_cert),
                                         (f"a token ({r.token_env})", token)) if not ok]  # fmt: skip
        if missing:
            raise UserError(f"{address} is not a loopback address: {' and '.join(missing)} required to serve on it")


def check_dialing(cfg: Config, address: str) -> None:
    """Refuse, in one line, to dial a non-loopback policy server in plaintext: the token and the camera frames
    would cross the network in the clear."""
    if not cfg.remote.tls_cert and not is_loopback(address):
        raise UserError(f"policy.remote {address} is not a loopback address: set remote.tls_cert (the server's "
                        "certificate) to reach it over TLS; plaintext is refused")  # fmt: skip
