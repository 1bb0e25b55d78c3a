"""The vehicle's HTTP client: system CAs, or the fleet's own CA for a private certificate."""

from __future__ import annotations

import ssl
from pathlib import Path

import httpx


def tls_context(ca_cert: Path | None) -> ssl.SSLContext:
    """Certificates checked against ``ca_cert`` if given, else the system's CAs."""
    if ca_cert is None:
        return ssl.create_default_context()
    try:
        return ssl.create_default_context(cafile=str(ca_cert))
    except (OSError, ssl.SSLError) as err:
        raise ValueError(f"cannot use CA certificate {ca_cert}: {err}") from None


def client(timeout_s: float, ca_cert: Path | None = None) -> httpx.Client:
    return httpx.Client(timeout=timeout_s, verify=tls_context(ca_cert))
