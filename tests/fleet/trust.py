"""Keys and a TUF repository for the fleet tests: root 2 of 3, targets 2 of 3 by default."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from raccon.fleet.service import Fleet
from raccon.fleet.signing import generate_keypair
from raccon.fleet.tuf_repo import Proposal
from raccon.onboard.bundle import load_bundle


@dataclass(frozen=True)
class Keys:
    """Private (``.key``) and public (``.pub``) files of the offline keys."""

    root: list[Path]  # private key files; the .pub beside each
    targets: list[Path]

    @staticmethod
    def pub(key: Path) -> Path:
        return key.with_suffix(".pub")


def make_keys(folder: Path, n_root: int = 3, n_targets: int = 3, prefix: str = "") -> Keys:
    root = [generate_keypair(folder, f"{prefix}root-{i}")[0] for i in range(1, n_root + 1)]
    targets = [generate_keypair(folder, f"{prefix}targets-{i}")[0]
               for i in range(1, n_targets + 1)]
    return Keys(root, targets)


def init_trust(fleet: Fleet, keys: Keys, root_threshold: int = 2, targets_threshold: int = 2,
               now: datetime | None = None, legacy_key: Path | None = None) -> Proposal:
    """Root v1 signed by ``root_threshold`` root keys; targets v1 by ``targets_threshold``."""
    root = keys.root[:root_threshold] + [Keys.pub(k) for k in keys.root[root_threshold:]]
    targets = keys.targets[:targets_threshold] + [Keys.pub(k)
                                                  for k in keys.targets[targets_threshold:]]
    prop = fleet.init_trust(root, root_threshold, targets, targets_threshold, now=now,
                            legacy_key=legacy_key)
    assert prop.complete
    return prop


def publish(fleet: Fleet, bundle: Path, keys: Keys, n_keys: int = 2,
            now: datetime | None = None, **kw: object) -> int:
    """Publish ``bundle`` signed by the first ``n_keys`` targets keys; its version."""
    prop = fleet.publish(bundle, keys.targets[:n_keys], now=now, **kw)  # type: ignore[arg-type]
    assert prop.complete and prop.release is not None
    return int(prop.release["version"])


def variant(bundle: Path, dest: Path, model_version: str) -> Path:
    """A copy of ``bundle`` whose bundle.json names another model version."""
    shutil.copytree(bundle, dest)
    meta = json.loads((dest / "bundle.json").read_text())
    meta["model_version"] = model_version
    (dest / "bundle.json").write_text(json.dumps(meta, indent=1))
    assert load_bundle(dest).version == model_version
    return dest


def root_file(store: Path, version: int = 1) -> Path:
    return store / "tuf" / "metadata" / f"{version}.root.json"
