"""A tiny data set and bundle for the fleet tests, keys and a fleet with its TUF repository,
and a local HTTP server for the URL layout."""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

from raccon.data.dataset import build_dataset
from raccon.fleet.service import Fleet
from raccon.training.train import train_bundle
from raccon.world.environments import parse_env_list
from tests.fleet.trust import Keys, init_trust, make_keys


@pytest.fixture
def keys(tmp_path: Path) -> Keys:
    """Three root and three targets keys of a fleet of the test's own."""
    return make_keys(tmp_path / "keys")


@pytest.fixture
def fleet(tmp_path: Path, keys: Keys) -> Iterator[Fleet]:
    """A fleet store with its TUF repository made (root 2 of 3, targets 2 of 3)."""
    f = Fleet(None, tmp_path / "store")
    try:
        init_trust(f, keys)
        yield f
    finally:
        f.close()


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One environment, one minute, 10 s blocks (so train, val and test all get rows)."""
    path = tmp_path_factory.mktemp("fleet-data") / "ds"
    build_dataset(path, parse_env_list("highway-day-clear"), minutes=1.0, block_s=10.0)
    return path


@pytest.fixture(scope="session")
def tiny_bundle(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bundle trained for 2 epochs on :func:`tiny_dataset`. Never modified by tests."""
    return train_bundle(tiny_dataset, tmp_path_factory.mktemp("fleet-model") / "m", epochs=2,
                        batch_size=256)


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture
def file_server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """(base URL, served directory): a real HTTP server on 127.0.0.1 serving a tmp tree."""
    root = tmp_path / "www"
    root.mkdir()
    server = ThreadingHTTPServer(("127.0.0.1", 0),
                                 functools.partial(_QuietHandler, directory=str(root)))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.01},
                              daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", root
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
