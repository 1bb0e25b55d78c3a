"""``raccon fleet`` (the service side) and ``raccon vehicle`` (one vehicle's side)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from raccon.cli import UserError, app, console, err_console, progress_bar, require, resolve_campaign
from raccon.cli import options as opt

fleet_app = typer.Typer(no_args_is_help=True,
                        help="The fleet service: logs in, retrained and signed models out.")
vehicle_app = typer.Typer(no_args_is_help=True,
                          help="One vehicle: drive with the Data Collector, upload, sync models.")
app.add_typer(fleet_app, name="fleet")
app.add_typer(vehicle_app, name="vehicle")

# Each command first checks the optional modules it needs (raccon.cli.require), so a missing
# extra is one line, "this command needs the 'fleet' extra: ...", before any work is done.
VEHICLE_MODULES = ("httpx", "cryptography", "tuf")  # the 'vehicle' extra: no database, no server

DbOpt = Annotated[str | None, typer.Option(
    "--db", help="database URL: sqlite:///PATH (default STORE/fleet.db) or "
                 "postgresql://USER@HOST:PORT/DB")]
StoreOpt = Annotated[Path, typer.Option("--store", help="file store directory")]
DEFAULT_STORE = Path("fleet-store")
CaOpt = Annotated[Path | None, typer.Option(
    "--ca-cert", help="CA certificate of an HTTPS fleet server (default: the system's)")]


def _fleet(db: str | None, store: Path, recover: bool = False) -> Any:
    require("sqlalchemy", "cryptography", "tuf")
    from raccon.fleet.service import Fleet
    from raccon.fleet.store import StoreMismatch

    try:
        return Fleet(db, store, recover=recover)
    except StoreMismatch as err:
        raise UserError(f"{err} (nothing was changed)") from None


@fleet_app.command("serve")
def fleet_serve(
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", parser=opt.int_in(1, 65535))] = 8750,
    max_batch_mb: Annotated[float, typer.Option(
        "--max-batch-mb", parser=opt.float_in(0.01, 1024, "MB"),
        help="largest upload body, 0.01 to 1024 MB")] = 8.0,
    max_uploads: Annotated[int, typer.Option(
        "--max-uploads", parser=opt.int_in(1, 1024),
        help="upload bodies held at once, 1 to 1024")] = 16,
    max_uploads_per_vehicle: Annotated[int, typer.Option(
        "--max-uploads-per-vehicle", parser=opt.int_in(1, 64),
        help="uploads one vehicle may have in flight, 1 to 64")] = 2,
    body_timeout_s: Annotated[float, typer.Option(
        "--body-timeout-s", parser=opt.float_in(1, 3600, "s"),
        help="time an upload's body may take to arrive, 1 to 3600 s")] = 60.0,
    quota_batches: Annotated[int, typer.Option(
        "--quota-batches", parser=opt.int_in(1, 1_000_000),
        help="batches a vehicle may store in an hour")] = 600,
    quota_mb: Annotated[float, typer.Option(
        "--quota-mb", parser=opt.float_in(0.01, 1_000_000, "MB"),
        help="MB a vehicle may store in an hour")] = 256.0,
    quota_refused: Annotated[int, typer.Option(
        "--quota-refused", parser=opt.int_in(1, 1_000_000),
        help="invalid batches a vehicle may send in an hour before it is turned away")] = 10,
    max_connections: Annotated[int, typer.Option(
        "--max-connections", parser=opt.int_in(1, 100_000),
        help="open connections at once (503 beyond)")] = 256,
    max_connections_per_ip: Annotated[int, typer.Option(
        "--max-connections-per-ip", parser=opt.int_in(0, 100_000),
        help="open connections from one address (0: no limit, behind a proxy)")] = 64,
    tls_cert: Annotated[Path | None, typer.Option(
        "--tls-cert", help="PEM certificate: serve HTTPS (with --tls-key)")] = None,
    tls_key: Annotated[Path | None, typer.Option("--tls-key", help="PEM private key")] = None,
) -> int:
    """Serve the fleet API (OpenAPI schema at /docs and /openapi.json).

    Plain HTTP sends tokens in the clear: use it on loopback or behind a TLS proxy, or give
    --tls-cert and --tls-key."""
    require("fastapi", "uvicorn", "sqlalchemy", "cryptography", "tuf")
    if (tls_cert is None) != (tls_key is None):
        raise UserError("--tls-cert and --tls-key go together")
    for f in (tls_cert, tls_key):
        if f is not None and not f.is_file():
            raise UserError(f"no such file: {f}")
    from raccon.fleet.app import Quota, serve
    from raccon.fleet.store import StoreBusy

    try:
        fleet = _fleet(db, store, recover=True)
    except StoreBusy as err:
        raise UserError(str(err)) from None
    fleet.max_batch_bytes = int(max_batch_mb * (1 << 20))
    rec = fleet.recovered
    if rec.get("tmp") or rec.get("orphan_logs"):
        console.print(f"recovered the store: removed {rec['tmp']} temporary files, moved "
                      f"{rec['orphan_logs']} unacknowledged log files to {store}/orphans")
    scheme = "https" if tls_cert else "http"
    console.print(f"fleet service on {scheme}://{host}:{port} (db {fleet.db.url}, store {store})")
    try:
        serve(fleet, host, port, ssl_certfile=str(tls_cert) if tls_cert else None,
              ssl_keyfile=str(tls_key) if tls_key else None, max_uploads=max_uploads,
              max_uploads_per_vehicle=max_uploads_per_vehicle, body_timeout_s=body_timeout_s,
              quota=Quota(quota_batches, int(quota_mb * (1 << 20)), quota_refused),
              max_connections=max_connections,
              max_connections_per_ip=max_connections_per_ip)
    finally:
        fleet.close()
    return 0


@fleet_app.command("keygen")
def fleet_keygen(
    out: Annotated[Path, typer.Option(
        "--out", help="directory for NAME.key (0600) and NAME.pub; keep it outside the "
                      "repository and the store, each offline key on its own medium")],
    name: Annotated[str, typer.Option(
        "--name", help="file name stem, e.g. root-1, targets-release")] = "signing",
) -> int:
    """Create an Ed25519 key pair (for a TUF role: root, targets)."""
    require("cryptography")
    from raccon.fleet.signing import generate_keypair, key_id, load_public_key

    key, pub = generate_keypair(out, name)
    console.print(f"private key: {key} (mode 0600)\npublic key:  {pub} "
                  f"(key id {key_id(load_public_key(pub))[:16]})")
    return 0


KeysOpt = Annotated[list[Path], typer.Option(
    "--key", help="a private targets key (.key); repeat for more signatures")]


def _print_proposal(prop: Any, fleet: Any) -> None:
    from raccon.fleet.tuf_repo import iter_proposal_lines

    for line in iter_proposal_lines(prop):
        console.print(line, markup=False)
    if prop.complete:
        what = ("" if prop.release is None else
                f"version {prop.release['version']} (model {prop.release['model_version']}) ")
        console.print(f"published {what}in targets v{prop.metadata.signed.version}, expiring "
                      f"{prop.metadata.signed.expires:%Y-%m-%dT%H:%M:%SZ}", markup=False)
    else:
        console.print(f"waiting for {prop.threshold - len(prop.signed_by)} more signature(s): "
                      "raccon fleet approve --key ANOTHER_TARGETS.key", markup=False)


@fleet_app.command("trust-init")
def fleet_trust_init(
    root_key: Annotated[list[Path], typer.Option(
        "--root-key", help="a root key: .key signs root v1, .pub is only listed; repeat")],
    targets_key: Annotated[list[Path], typer.Option(
        "--targets-key", help="a targets key (.pub, or .key to sign targets v1); repeat")],
    root_threshold: Annotated[int, typer.Option(
        "--root-threshold", parser=opt.int_in(1, 64))] = 2,
    targets_threshold: Annotated[int, typer.Option(
        "--targets-threshold", parser=opt.int_in(1, 64))] = 2,
    legacy_key: Annotated[Path | None, typer.Option(
        "--legacy-key", help="the earlier format's signing.key: signs a handover so vehicles "
                             "that trust only its signing.pub take the new root")] = None,
    timestamp_hours: Annotated[float, typer.Option(
        "--timestamp-hours", parser=opt.float_in(0.05, 720, "h"),
        help="timestamp lifetime, renewed by the server at half (0.05 to 720 h)")] = 6.0,
    snapshot_hours: Annotated[float, typer.Option(
        "--snapshot-hours", parser=opt.float_in(0.05, 8760, "h"))] = 24.0,
    targets_days: Annotated[float, typer.Option(
        "--targets-days", parser=opt.EXPIRY_DAYS,
        help="default targets lifetime (renew with raccon fleet renew)")] = 90.0,
    root_days: Annotated[float, typer.Option("--root-days", parser=opt.EXPIRY_DAYS)] = 365.0,
    no_carry_over: Annotated[bool, typer.Option(
        "--no-carry-over", help="start without the version published in the earlier "
                                "format")] = False,
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
) -> int:
    """Make the store's TUF repository: root v1, the online snapshot and timestamp keys
    (in STORE/tuf/keys), and targets v1 (carrying over the latest version published before)."""
    require("tuf")
    from datetime import timedelta

    from raccon.fleet.tuf_repo import Lifetimes

    life = Lifetimes(root=timedelta(days=root_days), targets=timedelta(days=targets_days),
                     snapshot=timedelta(hours=snapshot_hours),
                     timestamp=timedelta(hours=timestamp_hours))
    fleet = _fleet(db, store)
    try:
        prop = fleet.init_trust(root_key, root_threshold, targets_key, targets_threshold,
                                legacy_key=legacy_key, lifetimes=life,
                                carry_over=not no_carry_over)
        _print_proposal(prop, fleet)
    finally:
        fleet.close()
    console.print(f"give vehicles {store / 'tuf' / 'metadata' / '1.root.json'} "
                  "(raccon vehicle sync --trust-root)", markup=False)
    return 0


@fleet_app.command("approve")
def fleet_approve(
    key: Annotated[list[Path] | None, typer.Option(
        "--key", help="a private targets key (.key); repeat for more signatures")] = None,
    signed: Annotated[Path | None, typer.Option(
        "--signed", help="a copy of the proposal signed offline (raccon fleet "
                         "sign-proposal)")] = None,
    yes: Annotated[bool, typer.Option(
        "--yes", help="sign without asking (after reading the proposal otherwise)")] = False,
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
) -> int:
    """Show the proposal waiting (its signed content), then sign it; publish it at the
    threshold (with no key: one that has its signatures, after a failed publish)."""
    require("tuf")
    fleet = _fleet(db, store)
    try:
        shown = _confirm(fleet.repo().pending(), yes)
        _print_proposal(fleet.approve(key or [], signed_file=signed, expect=shown), fleet)
    finally:
        fleet.close()
    return 0


def _confirm(prop: Any, yes: bool) -> str:
    """Print what would be signed, all of it signed content; ask unless ``yes``. Returns
    the digest of what was shown (signing anything else is refused)."""
    from raccon.fleet.tuf_repo import iter_proposal_lines

    if prop is None:
        raise UserError("nothing is waiting for approval")
    for line in iter_proposal_lines(prop):
        console.print(line, markup=False)
    if not yes and not typer.confirm("sign it?", default=False):
        raise UserError("not signed")
    digest: str = prop.digest
    return digest


@fleet_app.command("sign-proposal")
def fleet_sign_proposal(
    proposal: Annotated[Path, typer.Argument(help="a copy of STORE/tuf/proposal.json")],
    key: KeysOpt,
    yes: Annotated[bool, typer.Option("--yes", help="sign without asking")] = False,
) -> int:
    """Sign a proposal on an offline machine (no store); bring the file back to the server
    and run raccon fleet approve --signed FILE."""
    require("tuf")
    import json as json_mod

    from raccon.fleet.tuf_repo import TrustError, proposal_from_doc, sign_proposal_file

    try:
        doc = json_mod.loads(proposal.read_bytes())
    except (OSError, ValueError) as err:
        raise UserError(f"cannot read the proposal {proposal}: {err}") from None
    try:
        _confirm(proposal_from_doc(doc, None, str(proposal)), yes)
        prop = sign_proposal_file(proposal, key)
    except TrustError as err:
        raise UserError(str(err)) from None
    console.print(f"{proposal}: {len(prop.metadata.signatures)} signature(s) now (checked "
                  "against the root when approved)", markup=False)
    return 0


@fleet_app.command("handover")
def fleet_handover(
    legacy_key: Annotated[Path, typer.Option(
        "--legacy-key", help="the earlier format's signing.key")],
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
) -> int:
    """Sign the migration handover (root v1's hash, by the earlier single key) again."""
    require("tuf")
    fleet = _fleet(db, store)
    try:
        path = fleet.handover(legacy_key)
    finally:
        fleet.close()
    console.print(f"wrote {path}", markup=False)
    return 0


@fleet_app.command("renew")
def fleet_renew(
    key: KeysOpt, db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
    expiry_days: Annotated[float | None, typer.Option(
        "--expiry-days", parser=opt.EXPIRY_DAYS, help="default: the store's")] = None,
) -> int:
    """Propose the targets in force again with a new expiry (before they expire)."""
    require("tuf")
    fleet = _fleet(db, store)
    try:
        _print_proposal(fleet.renew(key, expiry_days=expiry_days), fleet)
    finally:
        fleet.close()
    return 0


@fleet_app.command("withdraw")
def fleet_withdraw(db: DbOpt = None, store: StoreOpt = DEFAULT_STORE) -> int:
    """Drop the proposal waiting for approval."""
    require("tuf")
    fleet = _fleet(db, store)
    try:
        prop = fleet.withdraw()
    finally:
        fleet.close()
    console.print("nothing was waiting" if prop is None else f"withdrew {prop.describe()}",
                  markup=False)
    return 0


@fleet_app.command("rotate-root")
def fleet_rotate_root(
    sign_key: Annotated[list[Path], typer.Option(
        "--sign-key", help="a private root key, old or new (a threshold of each must sign), "
                           "or a new targets key to sign the targets again; repeat")],
    root_key: Annotated[list[Path] | None, typer.Option(
        "--root-key", help="the new root's keys (.pub or .key), replacing all; repeat")] = None,
    root_threshold: Annotated[int | None, typer.Option(
        "--root-threshold", parser=opt.int_in(1, 64))] = None,
    targets_key: Annotated[list[Path] | None, typer.Option(
        "--targets-key", help="the new targets keys, replacing all; repeat")] = None,
    targets_threshold: Annotated[int | None, typer.Option(
        "--targets-threshold", parser=opt.int_in(1, 64))] = None,
    rotate_online: Annotated[bool, typer.Option(
        "--rotate-online", help="new snapshot and timestamp keys (after a server "
                                "compromise)")] = False,
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
) -> int:
    """Sign a new root version; vehicles that trust the old one follow the chain."""
    require("tuf")
    fleet = _fleet(db, store)
    try:
        version, prop, dropped = fleet.repo().rotate_root(
            sign_key, root_key or None, root_threshold, targets_key or None,
            targets_threshold, rotate_online)
        console.print(f"root v{version} written", markup=False)
        if dropped is not None:
            console.print(f"dropped the proposal that was waiting ({dropped.describe()}): "
                          "the targets keys changed; propose it again", markup=False)
        if prop is not None:
            _print_proposal(prop, fleet)
    finally:
        fleet.close()
    return 0


def _add(db: str | None, store: Path, pid: str, role: str) -> int:
    fleet = _fleet(db, store)
    try:
        token = fleet.db.add_principal(pid, role)
    finally:
        fleet.close()
    err_console.print(f"{role} {pid} added. Its token (shown once, only its hash is kept):")
    print(token)
    return 0


@fleet_app.command("add-vehicle")
def fleet_add_vehicle(vehicle_id: str, db: DbOpt = None, store: StoreOpt = DEFAULT_STORE) -> int:
    """Register a vehicle and print its upload token once."""
    return _add(db, store, vehicle_id, "vehicle")


@fleet_app.command("add-admin")
def fleet_add_admin(name: str, db: DbOpt = None, store: StoreOpt = DEFAULT_STORE) -> int:
    """Register an administrator (for the /v1/admin API) and print its token once."""
    return _add(db, store, name, "admin")


@fleet_app.command("revoke-vehicle")
def fleet_revoke(vehicle_id: str, db: DbOpt = None, store: StoreOpt = DEFAULT_STORE) -> int:
    """Revoke a vehicle's (or administrator's) token."""
    fleet = _fleet(db, store)
    try:
        fleet.db.revoke(vehicle_id)
    finally:
        fleet.close()
    console.print(f"{vehicle_id} revoked")
    return 0


@fleet_app.command("reinstate-vehicle")
def fleet_reinstate(vehicle_id: str, db: DbOpt = None, store: StoreOpt = DEFAULT_STORE) -> int:
    """Give a revoked vehicle (or administrator) a new token, printed once; its batches feed
    retraining again."""
    fleet = _fleet(db, store)
    try:
        token = fleet.db.reinstate(vehicle_id)
    finally:
        fleet.close()
    err_console.print(f"vehicle {vehicle_id} reinstated. Its new token (shown once, only "
                      "its hash is kept):")
    print(token)
    return 0


@fleet_app.command("publish")
def fleet_publish(
    model: Annotated[Path, typer.Option("--model", help="bundle made by raccon train")],
    key: KeysOpt,
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
    expiry_days: Annotated[float | None, typer.Option(
        "--expiry-days", parser=opt.EXPIRY_DAYS,
        help="targets lifetime, 0.001 to 3650 days (default: the store's)")] = None,
) -> int:
    """Propose a bundle as the next version; published once the targets threshold signed."""
    require("tuf")
    fleet = _fleet(db, store)
    try:
        _print_proposal(fleet.publish(model, key, expiry_days=expiry_days), fleet)
    finally:
        fleet.close()
    return 0


@fleet_app.command("retrain")
def fleet_retrain(
    data: Annotated[Path, typer.Option("--data", help="base data set (raccon data build); its "
                                                      "val split is the reference for the gate")],
    key: KeysOpt,
    db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
    epochs: Annotated[int, typer.Option("--epochs", parser=opt.EPOCHS)] = 30,
    seed: Annotated[int, typer.Option("--seed", parser=opt.SEED)] = 0,
    seeds: Annotated[int, typer.Option(
        "--seeds", parser=opt.int_in(1, 20),
        help="training runs (seeds seed..seed+N-1): the gate judges their mean, with "
             "tolerances at least their spread (1 to 20)")] = 3,
    guard_s: Annotated[float, typer.Option("--guard-s", parser=opt.float_in(0, 3600, "s"),
                                           help="0 to 3600 s")] = 5.0,
    vehicle_cap: Annotated[float, typer.Option(
        "--vehicle-cap", parser=opt.float_in(0, 1000),
        help="most rows per vehicle, x the base training rows (0 to 1000)")] = 0.25,
    quarantine_pct: Annotated[float, typer.Option(
        "--quarantine-pct", parser=opt.float_in(0, 100, "%"),
        help="drop a batch whole above this % flagged")] = 2.0,
    mae_tolerance: Annotated[float, typer.Option(
        "--mae-tolerance", parser=opt.float_in(0, 1000),
        help="relative MAE increase allowed, 0 to 1000")] = 0.02,
    fp_tolerance: Annotated[float, typer.Option(
        "--fp-tolerance", parser=opt.float_in(0, 100, "points"),
        help="false-positive increase allowed, 0 to 100 percentage points")] = 0.1,
    expiry_days: Annotated[float | None, typer.Option(
        "--expiry-days", parser=opt.EXPIRY_DAYS)] = None,
) -> int:
    """Retrain on the stored logs plus DATA; propose it only if no worse than the current
    version (published at once when the keys given reach the targets threshold).

    Exit status 0 when a version was published or proposed, 3 when it was kept back.
    """
    require("torch", "tuf")  # retraining trains (the train extra)
    from raccon.fleet.retrain import retrain

    why = opt.SEED_RANGE.problem(seed + seeds - 1)  # every run's seed within the range
    if why is not None:
        raise UserError(f"--seed: got {seed} with --seeds {seeds}; the last run's seed, "
                        f"{seed + seeds - 1}, is {why}")

    fleet = _fleet(db, store)
    try:
        with progress_bar("retrain") as update:
            rep = retrain(fleet, data, key, epochs=epochs, seed=seed, guard_s=guard_s,
                          vehicle_cap=vehicle_cap, quarantine_pct=quarantine_pct,
                          mae_tolerance=mae_tolerance,
                          fp_tolerance=fp_tolerance, expiry_days=expiry_days, progress=update,
                          seeds=seeds)
    finally:
        fleet.close()
    rows = rep.fleet_rows
    console.print(f"fleet rows: {rows.get('kept', 0)} kept from {rows.get('batches', 0)} "
                  f"batches; excluded {rows.get('flagged_or_mitigating', 0)} flagged or "
                  f"mitigating, {rows.get('residual_screen', 0)} above the threshold, "
                  f"{rows.get('sustained_screen', 0)} with a sustained residual, "
                  f"{rows.get('guard', 0)} near them, {rows.get('quarantined', 0)} in "
                  f"quarantined trips, {rows.get('over_vehicle_cap', 0)} over the "
                  "per-vehicle cap")
    console.print(rep.reason, markup=False)
    if rep.published:
        console.print(f"version {rep.version} (model {rep.candidate_model_version})")
        return 0
    if rep.proposed is not None:
        now = "nothing is published" if rep.version is None else f"version {rep.version} stays"
        console.print(f"approve it with raccon fleet approve --key RELEASE.key; {now} until "
                      "then", markup=False)
        return 0
    console.print(f"kept version {rep.version}")
    return 3


@fleet_app.command("status")
def fleet_status(db: DbOpt = None, store: StoreOpt = DEFAULT_STORE,
                 as_json: Annotated[bool, typer.Option("--json")] = False) -> int:
    """Vehicles, stored batches and published versions."""
    fleet = _fleet(db, store)
    try:
        stats = fleet.stats()
        versions = fleet.db.list_versions()
        people = fleet.db.list_principals()
        trust = _trust_status(fleet)
    finally:
        fleet.close()
    if as_json:
        print(json.dumps({"stats": stats, "versions": versions, "principals": people,
                          "trust": trust}, indent=1))
        return 0
    t = Table(title="published versions")
    for c in ("version", "model", "created", "expires", "source"):
        t.add_column(c)
    for v in versions:
        t.add_row(str(v["version"]), v["model_version"], v["created_utc"], v["expires_utc"],
                  v["source"])
    console.print(t)
    if trust:
        console.print("TUF metadata expires: " + ", ".join(
            f"{r} {t}" for r, t in trust["expires"].items()), markup=False)
        if trust["pending"]:
            console.print(f"waiting for approval: {trust['pending']}", markup=False)
    else:
        console.print("no TUF repository yet: raccon fleet trust-init", markup=False)
    console.print(f"{len(people)} vehicles and administrators; {stats['batches']} batches, "
                  f"{stats['rows']} rows ({stats['flagged_rows']} flagged)")
    return 0


def _trust_status(fleet: Any) -> dict[str, Any]:
    repo = fleet.repo()
    if not repo.initialized:
        return {}
    pending = repo.pending()
    return {"expires": repo.expiries(), "pending": None if pending is None
            else pending.describe()}


# ------------------------------------------------------------------ vehicle side
@vehicle_app.command("drive")
def vehicle_drive(
    models: Annotated[Path, typer.Option("--models", help="synced models dir or a bundle")],
    env: Annotated[str, typer.Option("--env")],
    logs: Annotated[Path, typer.Option("--logs", help="where the Data Collector writes")],
    vehicle_id: Annotated[str, typer.Option("--vehicle-id", help="this vehicle's id")],
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.05),
                                           help="per trip, 0.05 to 1440 (24 h)")] = 5.0,
    attacks: Annotated[str | None, typer.Option(
        "--attacks", help="campaign file or builtin:NAME: one trip per attack")] = None,
    seed: Annotated[int, typer.Option("--seed", parser=opt.SEED)] = 0,
) -> int:
    """A simulated drive of a RACCON vehicle, logging with its Data Collector."""
    require(*VEHICLE_MODULES)
    from raccon.vehicle.drive import drive
    from raccon.vehicle.sync import SyncError

    campaign = resolve_campaign(attacks) if attacks else None
    opt.check_seeds(seed, len(campaign.attacks) if campaign is not None else 1)  # seed + trip
    try:
        with console.status("driving"):
            res = drive(models, env, logs, vehicle_id, minutes=minutes, campaign=campaign,
                        seed=seed)
    except SyncError as err:
        raise UserError(str(err)) from None
    t = Table(title=f"{vehicle_id} in {env}, model {res.model_version}")
    for c in ("trip", "collision", "THW<0.55 %", "THW>0.75 %", "anomaly %", "mitigation %"):
        t.add_column(c)
    for r in res.runs:
        thw = r["thw"]
        t.add_row(r["attack"], str(r["collision"]), f"{thw['below_pct'] or 0:.1f}",
                  f"{thw['above_pct'] or 0:.1f}", f"{r.get('anomaly_steps_pct', 0):.2f}",
                  f"{r.get('mitigation_pct', 0):.2f}")
    console.print(t)
    console.print(f"{len(res.batches)} batches -> {logs}")
    return 0


@vehicle_app.command("upload")
def vehicle_upload(
    server: Annotated[str, typer.Option("--server", help="e.g. http://127.0.0.1:8750")],
    token: Annotated[str, typer.Option("--token", envvar="RACCON_TOKEN")],
    logs: Annotated[Path, typer.Option("--logs")],
    ca_cert: CaOpt = None,
) -> int:
    """Send pending batches; each is marked sent only once the service acknowledges it."""
    require(*VEHICLE_MODULES)
    from raccon.vehicle.upload import UploadError, upload

    try:
        rep = upload(server, token, logs, ca_cert=ca_cert)
    except UploadError as err:
        raise UserError(str(err)) from None
    console.print(f"stored {len(rep.sent)}, already stored {len(rep.duplicate)}, rejected "
                  f"{len(rep.rejected)}, pending {len(rep.pending)}")
    for bid, why in rep.rejected.items():
        console.print(f"rejected {bid}: {why}", markup=False)
    if rep.error:
        raise UserError(f"upload stopped, {len(rep.pending)} batches still pending "
                        f"(run it again to resume): {rep.error}")
    return 0


@vehicle_app.command("sync")
def vehicle_sync(
    server: Annotated[str, typer.Option("--server")],
    models: Annotated[Path, typer.Option("--models", help="the vehicle's models directory")],
    trust_root: Annotated[Path | None, typer.Option(
        "--trust-root", help="the fleet's root.json (needed for the first sync; later the "
                             "root trusted last is used)")] = None,
    trust_key: Annotated[Path | None, typer.Option(
        "--trust-key", help="migration: the signing.pub of the fleet's format before TUF; "
                            "the first root is taken from its signed handover")] = None,
    ca_cert: CaOpt = None,
    deadline_s: Annotated[float, typer.Option(
        "--deadline-s", parser=opt.float_in(1, 86_400, "s"),
        help="the whole sync's time limit, 1 to 86400 s")] = 600.0,
    now: Annotated[str | None, typer.Option(
        "--now", help="for tests only: the UTC time (ISO 8601) to check expiry against, "
        "instead of the clock")] = None,
) -> int:
    """Download, verify and atomically install the latest model version."""
    require(*VEHICLE_MODULES)
    from datetime import UTC, datetime

    from raccon.vehicle.sync import SyncError, sync

    clock = None
    if now is not None:
        try:
            fixed = datetime.fromisoformat(now)
        except ValueError:
            raise UserError(f"--now: got {now!r}; expected an ISO 8601 time such as "
                            "2030-01-01T00:00:00Z") from None
        if fixed.tzinfo is None:
            raise UserError(f"--now: got {now!r}; give the time zone (Z for UTC)")
        fixed = fixed.astimezone(UTC)
        clock = lambda: fixed  # noqa: E731
    try:
        res = sync(server, models, trust_root=trust_root, trust_key=trust_key,
                   ca_cert=ca_cert, deadline_s=deadline_s, now=clock)
    except SyncError as err:
        raise UserError(f"{err}; keeping the installed version") from None
    console.print(res.message, markup=False)
    return 0
