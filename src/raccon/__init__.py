"""raccon: resilient CACC against V2V attacks."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

__version__ = "0.1.0"
_KEEP_CACHES = 4


def _numba_cache_dir() -> None:
    """Keep numba's on-disk cache keyed by the content of this package's sources.

    numba invalidates a cached kernel only when the file that defines it changes, not when
    a function it inlines from another module does (the on-board step composes kernels from
    nine modules), so an edited component could run stale. A cache directory named by a
    hash of every source file makes any change a fresh cache. ``NUMBA_CACHE_DIR``, when set, wins.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    try:
        for path in sorted(root.rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        cache = base / "raccon" / f"numba-{__version__}-{digest.hexdigest()[:16]}"
        cache.mkdir(parents=True, exist_ok=True)
        os.utime(cache)
        # keep the few most recently used caches (each source change makes a new one)
        old = sorted((p for p in cache.parent.glob("numba-*") if p != cache),
                     key=lambda p: p.stat().st_mtime, reverse=True)[_KEEP_CACHES - 1:]
        for stale in old:
            shutil.rmtree(stale, ignore_errors=True)
    except OSError:
        return  # unreadable sources or no writable cache: numba's own default applies
    os.environ["NUMBA_CACHE_DIR"] = str(cache)
    import sys

    numba_config = sys.modules.get("numba.core.config")
    if numba_config is not None:  # numba was imported first: tell its config too
        numba_config.CACHE_DIR = str(cache)  # type: ignore[attr-defined]


_numba_cache_dir()
