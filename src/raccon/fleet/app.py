"""The fleet service's HTTP API (FastAPI; the OpenAPI schema is at ``/openapi.json``).

Endpoints (``Authorization: Bearer <token>`` where marked):

* ``PUT /v1/vehicles/{vehicle_id}/batches/{batch_id}`` (vehicle token of that vehicle): body
  is one Data Collector batch (Parquet bytes). ``201 stored`` once the batch is durable,
  ``200 duplicate`` for the same id and bytes again, ``409`` for the same id with other bytes,
  ``413`` over the size limit, ``422`` invalid (the detail says why), ``401``/``403`` for a
  missing, wrong or revoked token or another vehicle's path.
* ``GET /v1/tuf/metadata/{N.root|N.targets|N.snapshot|timestamp}.json`` and
  ``GET /v1/tuf/targets/{path}``: the TUF repository (:mod:`raccon.fleet.tuf_repo`), what
  ``raccon vehicle sync`` reads; the timestamp is signed again when half its life has passed.
  Open to anyone: TUF's metadata protects what it serves, and a model is no secret worth a
  token (the thresholds in a bundle tell an attacker how far to bias; they are also in
  every vehicle, so a token would not keep them).
* ``GET /v1/tuf/handover.json``: the first root vouched for by the earlier signing key (for
  vehicles migrating from the format before TUF); ``GET /v1/models/...``, that format's routes,
  answers ``410`` with what to do.
* ``GET /v1/admin/vehicles``, ``POST /v1/admin/vehicles/{id}`` (returns the new token once),
  ``DELETE /v1/admin/vehicles/{id}``, ``GET /v1/admin/batches``, ``GET /v1/admin/stats``
  (administrator token).
* ``GET /healthz``.

A refused batch's JSON body carries ``"refused": true`` beside the ``detail``, so a client can
tell a batch that will never be accepted from any other failure (which it retries).

Limits against a hostile vehicle (each answers at once, with a reason):

* a vehicle has at most ``max_uploads_per_vehicle`` uploads in flight (``429``);
* a body is spooled as it arrives and takes one of the ``max_uploads`` slots only once it is
  complete, so bodies that stall hold no slot, whichever vehicles send them; it must arrive
  within ``body_timeout_s`` (``408``);
* a vehicle may store at most ``quota.batches`` batches and ``quota.bytes`` bytes an hour,
  and have at most ``quota.refused`` batches refused (invalid, over the size limit, or in
  conflict; counted since the server started) (``429`` with ``Retry-After``: past the
  last, its uploads are turned away before their bodies are read);
* a batch is decoded in a memory-capped worker process (:mod:`raccon.fleet.validate`), in
  a lane of its own for a vehicle whose batches were refused in the last hour;
* a request with both ``Content-Length`` and ``Transfer-Encoding`` is refused (``400``: the two
  framings disagree about where the body ends, which a proxy in front may read otherwise);
* a client that goes away mid-upload is dropped without an error in the log;
* under :func:`serve`, open connections are capped, in all and per client address, and a
  connection must send each request's headers within :data:`HEADER_TIMEOUT_S`
  (slowloris). Behind a proxy every client has the proxy's address: the per-address cap is
  then the proxy's to enforce (``--max-connections-per-ip 0``).

Model downloads are open to anyone who reaches the server, as package mirrors are: their
integrity comes from the signed metadata, not from who fetched them, and a vehicle that
fetches before it is registered still verifies everything. What they reveal (the model and
its thresholds) is what any vehicle of the fleet carries.
(No ``from __future__ import annotations`` here: FastAPI resolves the dependency annotations
of the nested handlers at run time.)
"""

import asyncio
import ipaddress
import logging
import math
import tempfile
import time
from collections import Counter, deque
from dataclasses import dataclass
from datetime import timedelta
from typing import Annotated, Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Receive, Scope, Send

import raccon
from raccon.fleet.db import ROLE_ADMIN, ROLE_VEHICLE, FleetDBError, Principal, utc_now
from raccon.fleet.service import BatchConflict, Fleet
from raccon.fleet.tuf_repo import RepositoryBusy
from raccon.fleet.validate import BatchInvalid, ValidatorUnavailable

_bearer = HTTPBearer(auto_error=False)


SPOOL_BYTES = 1 << 20
"""An upload's body is held in memory up to this size, and spooled to the store's ``tmp``
beyond it, until the whole body is here."""
SUSPECT_SLOTS = 2
"""Upload slots for vehicles whose batches were refused in the last hour (apart from the
``max_uploads`` of the others)."""
SLOT_WAIT_S = 30.0
"""The longest a complete upload waits for a slot before it is answered ``503``."""
LEGACY_GONE = ("this fleet serves model updates through The Update Framework now: update "
               "raccon on the vehicle and run raccon vehicle sync with --trust-key (the "
               "fleet's signing.pub, for the handover) or --trust-root (the fleet's root.json)")
"""The answer (``410``) of the routes of the format before TUF, to vehicles that use them."""
log = logging.getLogger("raccon.fleet")


@dataclass(frozen=True)
class Quota:
    """What one vehicle may store in an hour (a rolling hour, counted from the database)."""

    batches: int = 600
    """Ten a minute: a vehicle's Data Collector writes one a minute of driving."""
    bytes: int = 256 << 20
    """About 14 times what an hour of driving at 100 Hz takes (about 18 MB)."""
    refused: int = 10
    """Batches refused: past this many in an hour, the vehicle's uploads are turned away
    before their bodies are read (an honest collector writes valid batches). A vehicle with
    one refused is validated in the ``suspect`` lane meanwhile."""


def refused(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail, "refused": True}, status_code=status)


class OneFraming:
    """ASGI middleware: a request must not carry both ``Content-Length`` and
    ``Transfer-Encoding`` (RFC 9112 6.3: a sign of request smuggling)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            names = {k.lower() for k, _ in scope.get("headers", ())}
            if b"content-length" in names and b"transfer-encoding" in names:
                resp = refused(400, "a request may carry Content-Length or Transfer-Encoding, "
                                    "not both")
                await resp(scope, receive, send)
                return
        await self.app(scope, receive, send)


def create_app(fleet: Fleet, max_uploads: int = 16, max_uploads_per_vehicle: int = 2,
               body_timeout_s: float = 60.0, quota: Quota | None = None) -> FastAPI:
    """The API over one :class:`Fleet` (the caller owns and closes it).

    Bodies arriving are spooled: in memory up to :data:`SPOOL_BYTES` each (so at most
    that times the open connections), on disk beyond it; ``max_uploads`` complete batches
    (plus :data:`SUSPECT_SLOTS`) are held and validated at once, so memory stays below
    about ``max_connections x SPOOL_BYTES + 2 x max_uploads x`` the batch size limit; see
    the module docstring for the limits per vehicle."""
    quota = quota or Quota()
    app = FastAPI(title="raccon fleet service", version=raccon.__version__,
                  description="Vehicles upload Data Collector logs and download signed "
                              "model bundles.")
    app.state.fleet = fleet
    app.add_middleware(OneFraming)
    slots = asyncio.Semaphore(max_uploads)
    suspect_slots = asyncio.Semaphore(SUSPECT_SLOTS)
    in_flight: Counter[str] = Counter()
    refusals: dict[str, deque[float]] = {}  # per vehicle, when its batches were refused

    def principal(cred: Annotated[HTTPAuthorizationCredentials | None,
                                  Depends(_bearer)]) -> Principal:
        if cred is None:
            raise HTTPException(401, "missing bearer token",
                                headers={"WWW-Authenticate": "Bearer"})
        who = fleet.db.authenticate(cred.credentials)
        if who is None:
            raise HTTPException(401, "unknown or revoked token",
                                headers={"WWW-Authenticate": "Bearer"})
        return who

    def admin(who: Annotated[Principal, Depends(principal)]) -> Principal:
        if who.role != ROLE_ADMIN:
            raise HTTPException(403, "administrator token required")
        return who

    @app.get("/healthz")
    def healthz() -> dict[str, Any]:
        return {"status": "ok", "version": raccon.__version__}

    @app.put("/v1/vehicles/{vehicle_id}/batches/{batch_id}", status_code=201)
    async def upload(vehicle_id: str, batch_id: str, request: Request,
                     who: Annotated[Principal, Depends(principal)]) -> JSONResponse:
        if who.role != ROLE_VEHICLE or who.id != vehicle_id:
            raise HTTPException(403, f"this token may write only {who.id!r}'s logs"
                                if who.role == ROLE_VEHICLE else "vehicle token required")
        cap = fleet.max_batch_bytes
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > cap:
            refusals.setdefault(vehicle_id, deque()).append(time.monotonic())
            return refused(413, f"batch of {declared} bytes is over the limit of {cap}")
        recent = refusals.get(vehicle_id)
        if recent is not None:
            while recent and recent[0] < time.monotonic() - 3600:
                recent.popleft()
            if len(recent) >= quota.refused:
                retry = max(1, math.ceil(recent[0] + 3600 - time.monotonic()))
                return JSONResponse({"detail": f"{len(recent)} batches of {vehicle_id} were "
                                               f"refused as invalid in the last hour (at most "
                                               f"{quota.refused})"}, status_code=429,
                                    headers={"Retry-After": str(retry)})
        if in_flight[vehicle_id] >= max_uploads_per_vehicle:
            return JSONResponse({"detail": f"{vehicle_id} already has "
                                           f"{max_uploads_per_vehicle} uploads in flight"},
                                status_code=429, headers={"Retry-After": "5"})
        in_flight[vehicle_id] += 1
        # the body is spooled (to disk past SPOOL_BYTES) as it arrives; a slot, which bounds
        # the batches held in memory and validated at once, is taken only once it is here,
        # so bodies that stall hold a connection and no slot
        spool = tempfile.SpooledTemporaryFile(max_size=SPOOL_BYTES, mode="w+b",
                                              dir=str(fleet.store.tmp))
        try:
            over = await run_in_threadpool(_over_quota, fleet, quota, vehicle_id,
                                           int(declared) if declared and declared.isdigit()
                                           else 0)
            if over is not None:
                return _turned_away(*over)
            n = 0
            try:
                async with asyncio.timeout(body_timeout_s):
                    async for chunk in request.stream():
                        n += len(chunk)
                        if n > cap:
                            refusals.setdefault(vehicle_id, deque()).append(time.monotonic())
                            return refused(413, f"batch is over the limit of {cap} bytes")
                        spool.write(chunk)
            except TimeoutError:
                return JSONResponse({"detail": f"the batch's body did not arrive within "
                                               f"{body_timeout_s:g} s"}, status_code=408)
            except ClientDisconnect:  # it went away: nobody to answer
                return JSONResponse({"detail": "client disconnected"}, status_code=400)
            over = await run_in_threadpool(_over_quota, fleet, quota, vehicle_id, n)
            if over is not None:  # a body without a Content-Length, now counted
                return _turned_away(*over)
            # a vehicle with batches refused lately waits for a slot of its own kind (and is
            # validated in a lane of its own), so its uploads never take the honest ones'
            suspect = bool(refusals.get(vehicle_id))
            lane = suspect_slots if suspect else slots
            try:
                async with asyncio.timeout(SLOT_WAIT_S):
                    await lane.acquire()
            except TimeoutError:
                return JSONResponse({"detail": "the server is busy; send the batch again"},
                                    status_code=503, headers={"Retry-After": "5"})
            try:
                spool.seek(0)
                data = spool.read()
                res = await run_in_threadpool(fleet.store_batch, vehicle_id, batch_id, data,
                                              None, suspect)
            except BatchInvalid as err:
                refusals.setdefault(vehicle_id, deque()).append(time.monotonic())
                return refused(422, f"invalid batch: {err}")
            except BatchConflict as err:
                refusals.setdefault(vehicle_id, deque()).append(time.monotonic())
                return refused(409, str(err))
            except ValidatorUnavailable as err:  # no verdict: the vehicle keeps it, retries
                if err.strike:
                    refusals.setdefault(vehicle_id, deque()).append(time.monotonic())
                return JSONResponse({"detail": str(err)}, status_code=503,
                                    headers={"Retry-After": "5"})
            finally:
                lane.release()
        finally:
            spool.close()
            in_flight[vehicle_id] -= 1
            if not in_flight[vehicle_id]:
                del in_flight[vehicle_id]
        body = {"status": res.status, "batch_id": batch_id, "rows": res.record.rows,
                "sha256": res.record.sha256}
        return JSONResponse(body, status_code=201 if res.status == "stored" else 200)

    repo = fleet.repo()

    @app.get("/v1/tuf/metadata/{name}")
    def tuf_metadata(name: str) -> FileResponse:
        if name == "timestamp.json":
            try:  # signs snapshot and timestamp again when due
                repo.refresh_online()
            except RepositoryBusy:
                pass  # a publisher is writing them right now
            except (ValueError, OSError) as err:  # the one on disk may be valid for hours
                log.error("cannot sign the timestamp again (serving the one on disk): %s",
                          err)
        try:
            path = repo.metadata_file(name)
        except (ValueError, OSError) as err:
            raise HTTPException(503, f"the update repository cannot answer: {err}") from None
        if path is None:
            raise HTTPException(404, f"no metadata {name!r}")
        return FileResponse(path, media_type="application/json")

    @app.get("/v1/tuf/targets/{path:path}")
    def tuf_target(path: str) -> FileResponse:
        found = repo.target_file(path, fleet.store.models)
        if found is None:
            raise HTTPException(404, f"no target {path!r}")
        return FileResponse(found, media_type="application/octet-stream")

    @app.get("/v1/tuf/handover.json")
    def tuf_handover() -> FileResponse:
        path = repo.dir / "handover.json"
        if not path.is_file():
            raise HTTPException(404, "this fleet has no handover from an earlier signing key")
        return FileResponse(path, media_type="application/json")

    @app.get("/v1/models/{rest:path}")
    def legacy_models(rest: str) -> JSONResponse:
        return JSONResponse({"detail": LEGACY_GONE}, status_code=410)

    @app.get("/v1/admin/vehicles")
    def vehicles(_: Annotated[Principal, Depends(admin)]) -> list[dict[str, Any]]:
        return fleet.db.list_principals()

    @app.post("/v1/admin/vehicles/{vehicle_id}", status_code=201)
    def add_vehicle(vehicle_id: str, _: Annotated[Principal, Depends(admin)]) -> dict[str, str]:
        try:
            return {"vehicle_id": vehicle_id, "token": fleet.db.add_principal(vehicle_id)}
        except FleetDBError as err:
            raise HTTPException(409, str(err)) from None

    @app.delete("/v1/admin/vehicles/{vehicle_id}")
    def revoke_vehicle(vehicle_id: str,
                       _: Annotated[Principal, Depends(admin)]) -> dict[str, str]:
        try:
            fleet.db.revoke(vehicle_id)
        except FleetDBError as err:
            raise HTTPException(404, str(err)) from None
        return {"vehicle_id": vehicle_id, "status": "revoked"}

    @app.get("/v1/admin/batches")
    def list_batches(_: Annotated[Principal, Depends(admin)],
                     vehicle: str | None = None) -> list[dict[str, Any]]:
        return [r.__dict__ for r in fleet.db.list_batches(vehicle)]

    @app.get("/v1/admin/stats")
    def stats(_: Annotated[Principal, Depends(admin)]) -> dict[str, Any]:
        return fleet.stats()

    return app


def _address_key(host: str) -> str:
    """What the per-address cap counts: an IPv4 address, or an IPv6 /64 (a client holds a
    whole /64 and could rotate within it)."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host
    if ip.version == 6:
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


def _turned_away(detail: str, retry: int) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=429, headers={"Retry-After": str(retry)})


def _over_quota(fleet: Fleet, quota: Quota, vehicle_id: str, incoming: int
                ) -> tuple[str, int] | None:
    """Why ``vehicle_id`` may not store more now, and in how many seconds it may; None if
    it may."""
    since = utc_now() - timedelta(hours=1)
    batches, stored, oldest = fleet.db.recent_usage(vehicle_id, since)
    if batches < quota.batches and stored + incoming <= quota.bytes:
        return None
    retry = 60 if oldest is None else max(1, math.ceil(
        (oldest + timedelta(hours=1) - utc_now()).total_seconds()))
    if batches >= quota.batches:
        return (f"{vehicle_id} stored {batches} batches in the last hour (quota "
                f"{quota.batches})", retry)
    return (f"{vehicle_id} stored {stored} bytes in the last hour; {incoming} more would pass "
            f"the quota of {quota.bytes}", retry)


def serve(fleet: Fleet, host: str = "127.0.0.1", port: int = 8750,
          log_level: str = "warning", ssl_certfile: str | None = None,
          ssl_keyfile: str | None = None, max_uploads: int = 16,
          max_uploads_per_vehicle: int = 2, body_timeout_s: float = 60.0,
          quota: Quota | None = None, max_connections: int = 256,
          max_connections_per_ip: int = 64) -> None:
    """Run the API under uvicorn until interrupted (HTTPS when given a certificate and key:
    tokens travel in the clear otherwise, so serve plain HTTP on loopback or behind a TLS
    proxy only)."""
    import uvicorn

    # open connections are capped (503 beyond), an idle one closed after 5 s, and one whose
    # request's headers do not arrive within HEADER_TIMEOUT_S (slowloris) closed then
    app = create_app(fleet, max_uploads, max_uploads_per_vehicle, body_timeout_s, quota)
    uvicorn.run(app, host=host, port=port, log_level=log_level,
                timeout_graceful_shutdown=5, ssl_certfile=ssl_certfile,
                ssl_keyfile=ssl_keyfile, limit_concurrency=max_connections,
                timeout_keep_alive=5,
                http=_guarded_protocol(max_connections_per_ip))


HEADER_TIMEOUT_S = 10.0
"""How long a connection may take to send a request's headers (from when it opened, or from
its previous response) before it is closed."""


def _guarded_protocol(per_ip: int) -> type:
    """uvicorn's h11 protocol with a deadline for each request's headers (uvicorn closes an
    idle connection only after a response, so one that never finishes its first request's
    headers, or sends them a byte at a time, would stay open for ever) and at most
    ``per_ip`` open connections from one address (0: no limit), so that one client cannot
    take every connection the server allows."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    open_from: Counter[str] = Counter()

    class HeaderDeadline(H11Protocol):
        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._ip = _address_key(self.client[0] if self.client else "")
            open_from[self._ip] += 1
            self._arm()
            if per_ip and open_from[self._ip] > per_ip:
                transport.close()

        def _arm(self) -> None:
            self._waiting_since = self.cycle  # a new cycle is a request whose headers came
            self._deadline = self.loop.call_later(HEADER_TIMEOUT_S, self._expire)

        def _expire(self) -> None:
            if self.cycle is self._waiting_since and not self.transport.is_closing():
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.cycle is not self._waiting_since:
                self._deadline.cancel()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._deadline.cancel()
            self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            self._deadline.cancel()
            open_from[self._ip] -= 1
            if open_from[self._ip] <= 0:
                del open_from[self._ip]
            super().connection_lost(exc)

    return HeaderDeadline
