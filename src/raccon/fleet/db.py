"""The fleet service's metadata: vehicles and their token hashes, stored batches, versions.

One SQLAlchemy Core schema for both back ends:

* SQLite (the default, one file): opened in WAL mode with ``synchronous=FULL``, so a commit
  is on disk when it returns (an acknowledged batch survives a crash), and a busy timeout so
  concurrent uploads queue instead of failing.
* PostgreSQL, with a ``postgresql+psycopg://`` URL (or ``postgresql://``, mapped to psycopg).

Tokens: a token is 32 random bytes (URL-safe base64) shown once; the database keeps only its
SHA-256. A fast hash is enough for a secret of 256 random bits (there is nothing to brute
force), and lookup by hash needs no per-token salt. A revoked token stays in the table (with
``revoked_utc``) so that its id cannot be re-issued silently.
"""

from __future__ import annotations

import contextlib
import hashlib
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from raccon.ids import ID_RE  # noqa: F401  (re-exported: the rule lives in raccon.ids)
from raccon.ids import check_id as _check_id

ROLE_VEHICLE = "vehicle"
ROLE_ADMIN = "admin"

metadata = sa.MetaData()
principals = sa.Table(
    "principals", metadata,
    sa.Column("id", sa.String(64), primary_key=True),
    sa.Column("role", sa.String(16), nullable=False),
    sa.Column("token_sha256", sa.String(64), nullable=False, unique=True),
    sa.Column("created_utc", sa.String(32), nullable=False),
    sa.Column("revoked_utc", sa.String(32), nullable=True),
)
batches = sa.Table(
    "batches", metadata,
    # a batch id is the vehicle's: keyed by (vehicle, id), so no vehicle can claim another's
    sa.Column("vehicle_id", sa.String(64), primary_key=True),
    sa.Column("batch_id", sa.String(36), primary_key=True),
    sa.Column("env", sa.String(64), nullable=False),
    sa.Column("day", sa.String(10), nullable=False),
    sa.Column("start_utc", sa.String(40), nullable=False),
    sa.Column("model_version", sa.String(64), nullable=False),
    sa.Column("rows", sa.Integer, nullable=False),
    sa.Column("flagged_rows", sa.Integer, nullable=False),
    sa.Column("bytes", sa.Integer, nullable=False),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("path", sa.String(300), nullable=False),
    sa.Column("received_utc", sa.String(32), nullable=False),
)
_usage_index = sa.Index("batches_vehicle_received", batches.c.vehicle_id,
                        batches.c.received_utc)
fleet_meta = sa.Table(
    "fleet_meta", metadata,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("value", sa.String(200), nullable=False),
)
versions = sa.Table(
    "versions", metadata,
    sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("model_version", sa.String(64), nullable=False),
    sa.Column("created_utc", sa.String(32), nullable=False),
    sa.Column("expires_utc", sa.String(32), nullable=False),
    sa.Column("source", sa.String(300), nullable=False),
    sa.Column("report", sa.Text, nullable=False),
)


class FleetDBError(ValueError):
    """A database URL that cannot be used, or a request the metadata refuses."""


def utc_now() -> datetime:
    return datetime.now(UTC)


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _reinstated_key(pid: str) -> str:
    """The ``fleet_meta`` key of when ``pid`` was last reinstated (an id may be 64 long)."""
    return "reinstated:" + hashlib.sha256(pid.encode()).hexdigest()[:40]


def token_sha256(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def check_id(kind: str, value: str) -> str:
    """:func:`raccon.ids.check_id`, failing as a :class:`FleetDBError`."""
    return _check_id(kind, value, FleetDBError)


def make_engine(url: str) -> Engine:
    """An engine for a SQLite or PostgreSQL URL, with the settings described above."""
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url[len("postgresql://"):]
    try:
        parsed = sa.engine.make_url(url)
    except sa.exc.ArgumentError as err:
        raise FleetDBError(f"invalid database URL {url!r}: {err}") from None
    if parsed.get_backend_name() == "sqlite":
        engine = sa.create_engine(url, connect_args={"timeout": 30, "check_same_thread": False},
                                  pool_size=8, max_overflow=8)

        @sa.event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        return engine
    if parsed.get_backend_name() == "postgresql":
        return sa.create_engine(url, pool_size=8, max_overflow=8, pool_pre_ping=True)
    raise FleetDBError(f"unsupported database {parsed.get_backend_name()!r} in {url!r}: "
                       "use sqlite:///PATH or postgresql://USER@HOST:PORT/DB")


@dataclass(frozen=True)
class Principal:
    id: str
    role: str


@dataclass(frozen=True)
class BatchRecord:
    batch_id: str
    vehicle_id: str
    env: str
    day: str
    start_utc: str
    model_version: str
    rows: int
    flagged_rows: int
    bytes: int
    sha256: str
    path: str
    received_utc: str


class FleetDB:
    """Metadata access; every method is one short transaction."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        try:
            metadata.create_all(self.engine)
            # what each upload's quota check reads (a database made before it gets it too;
            # another process creating it at the same moment is as good)
            with contextlib.suppress(sa.exc.OperationalError, sa.exc.ProgrammingError):
                _usage_index.create(self.engine, checkfirst=True)
        except sa.exc.OperationalError as err:
            raise FleetDBError(f"cannot open database {url!r}: {err.orig}") from None

    def close(self) -> None:
        self.engine.dispose()

    @contextmanager
    def _tx(self) -> Iterator[Connection]:
        with self.engine.begin() as conn:
            yield conn

    # ---------------------------------------------------------------- fleet facts
    def get_meta(self, key: str) -> str | None:
        with self.engine.connect() as conn:
            row = conn.execute(sa.select(fleet_meta.c.value)
                               .where(fleet_meta.c.key == key)).first()
        return None if row is None else str(row[0])

    def claim_meta(self, key: str, value: str) -> str:
        """Set ``key`` unless it is set; returns the value now stored (first writer wins)."""
        try:
            with self._tx() as conn:
                conn.execute(fleet_meta.insert().values(key=key, value=value))
        except sa.exc.IntegrityError:
            pass
        got = self.get_meta(key)
        assert got is not None
        return got

    # ---------------------------------------------------------------- principals
    def add_principal(self, pid: str, role: str = ROLE_VEHICLE,
                      now: datetime | None = None) -> str:
        """Register a vehicle (or an administrator); returns its token, which is not stored."""
        check_id(role, pid)
        if role not in (ROLE_VEHICLE, ROLE_ADMIN):
            raise FleetDBError(f"unknown role {role!r}")
        token = secrets.token_urlsafe(32)
        with self._tx() as conn:
            if conn.execute(sa.select(principals.c.id).where(principals.c.id == pid)).first():
                raise FleetDBError(f"{pid!r} is already registered (a revoked one gets a new "
                                   "token with raccon fleet reinstate-vehicle)")
            conn.execute(principals.insert().values(
                id=pid, role=role, token_sha256=token_sha256(token),
                created_utc=_iso(now or utc_now()), revoked_utc=None))
        return token

    def revoke(self, pid: str, now: datetime | None = None) -> None:
        with self._tx() as conn:
            res = conn.execute(principals.update().where(
                (principals.c.id == pid) & principals.c.revoked_utc.is_(None)
            ).values(revoked_utc=_iso(now or utc_now())))
            if res.rowcount == 0:
                raise FleetDBError(f"no active vehicle or administrator {pid!r}")

    def reinstate(self, pid: str, now: datetime | None = None) -> str:
        """Give a revoked vehicle (or administrator) a new token; returns it. What it stored
        before it was reinstated stays out of retraining (a vehicle is revoked because it
        is not trusted); what it stores from now on counts."""
        token = secrets.token_urlsafe(32)
        key = _reinstated_key(pid)
        with self._tx() as conn:
            res = conn.execute(principals.update().where(
                (principals.c.id == pid) & principals.c.revoked_utc.is_not(None)
            ).values(revoked_utc=None, token_sha256=token_sha256(token)))
            if res.rowcount == 0:
                raise FleetDBError(f"no revoked vehicle or administrator {pid!r}")
            conn.execute(fleet_meta.delete().where(fleet_meta.c.key == key))
            conn.execute(fleet_meta.insert().values(key=key, value=_iso(now or utc_now())))
        return token

    def recent_usage(self, vehicle_id: str, since: datetime
                     ) -> tuple[int, int, datetime | None]:
        """Batches and bytes ``vehicle_id`` stored since ``since``, and when the oldest of
        them arrived."""
        q = (sa.select(sa.func.count(), sa.func.sum(batches.c.bytes),
                       sa.func.min(batches.c.received_utc))
             .where((batches.c.vehicle_id == vehicle_id)
                    & (batches.c.received_utc >= _iso(since))))
        with self.engine.connect() as conn:
            n, total, oldest = conn.execute(q).one()
        when = (datetime.strptime(oldest, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=UTC)
                if oldest else None)
        return int(n), int(total or 0), when

    def authenticate(self, token: str) -> Principal | None:
        """The principal whose live token this is, or ``None``."""
        if not token or len(token) > 256:
            return None
        digest = token_sha256(token)
        with self.engine.connect() as conn:
            row = conn.execute(sa.select(principals.c.id, principals.c.role,
                                         principals.c.token_sha256, principals.c.revoked_utc)
                               .where(principals.c.token_sha256 == digest)).first()
        if row is None or row.revoked_utc is not None:
            return None
        if not secrets.compare_digest(row.token_sha256, digest):
            return None
        return Principal(row.id, row.role)

    def list_principals(self) -> list[dict[str, Any]]:
        with self.engine.connect() as conn:
            rows = conn.execute(sa.select(principals.c.id, principals.c.role,
                                          principals.c.created_utc, principals.c.revoked_utc)
                                .order_by(principals.c.id)).all()
        return [dict(r._mapping) for r in rows]

    # ---------------------------------------------------------------- batches
    def get_batch(self, vehicle_id: str, batch_id: str) -> BatchRecord | None:
        with self.engine.connect() as conn:
            row = conn.execute(sa.select(batches).where(
                (batches.c.vehicle_id == vehicle_id) & (batches.c.batch_id == batch_id))).first()
        return None if row is None else BatchRecord(**row._mapping)

    def insert_batch(self, rec: BatchRecord) -> bool:
        """Record a stored batch; ``False`` if the id was already recorded (a race lost)."""
        try:
            with self._tx() as conn:
                conn.execute(batches.insert().values(**rec.__dict__))
        except sa.exc.IntegrityError:
            return False
        return True

    def list_batches(self, vehicle_id: str | None = None, active_only: bool = False
                     ) -> list[BatchRecord]:
        q = sa.select(batches).order_by(batches.c.vehicle_id, batches.c.start_utc,
                                        batches.c.batch_id)
        if vehicle_id is not None:
            q = q.where(batches.c.vehicle_id == vehicle_id)
        if active_only:  # retraining's rule: not a revoked vehicle's batches, and not those
            # a reinstated one stored before it was reinstated
            revoked = sa.select(principals.c.id).where(principals.c.revoked_utc.is_not(None))
            q = q.where(batches.c.vehicle_id.not_in(revoked))
        with self.engine.connect() as conn:
            rows = [BatchRecord(**r._mapping) for r in conn.execute(q).all()]
            since = {} if not active_only else {
                k: v for k, v in conn.execute(sa.select(fleet_meta.c.key, fleet_meta.c.value)
                                              .where(fleet_meta.c.key.like("reinstated:%")))
                .all()}
        if since:
            rows = [r for r in rows
                    if r.received_utc >= since.get(_reinstated_key(r.vehicle_id), "")]
        return rows

    def batch_totals(self) -> dict[str, dict[str, int]]:
        """Per vehicle: batches, rows and flagged rows stored."""
        q = (sa.select(batches.c.vehicle_id, sa.func.count(), sa.func.sum(batches.c.rows),
                       sa.func.sum(batches.c.flagged_rows))
             .group_by(batches.c.vehicle_id).order_by(batches.c.vehicle_id))
        with self.engine.connect() as conn:
            return {v: {"batches": int(n), "rows": int(r or 0), "flagged_rows": int(f or 0)}
                    for v, n, r, f in conn.execute(q).all()}

    def batch_paths(self) -> set[str]:
        with self.engine.connect() as conn:
            return {r[0] for r in conn.execute(sa.select(batches.c.path)).all()}

    # ---------------------------------------------------------------- versions
    def latest_version(self) -> dict[str, Any] | None:
        with self.engine.connect() as conn:
            row = conn.execute(sa.select(versions).order_by(versions.c.version.desc())
                               .limit(1)).first()
        return None if row is None else dict(row._mapping)

    def list_versions(self) -> list[dict[str, Any]]:
        with self.engine.connect() as conn:
            rows = conn.execute(sa.select(versions).order_by(versions.c.version)).all()
        return [dict(r._mapping) for r in rows]

    def add_version(self, version: int, model_version: str, created: datetime,
                    expires: datetime, source: str, report: str) -> None:
        try:
            with self._tx() as conn:
                conn.execute(versions.insert().values(
                    version=version, model_version=model_version, created_utc=_iso(created),
                    expires_utc=_iso(expires), source=source, report=report))
        except sa.exc.IntegrityError:
            raise FleetDBError(f"version {version} is already published") from None
