"""The fleet service's HTTP API (FastAPI; the OpenAPI schema is at ``/openapi.json``).

Endpoints (``Authorization: Bearer <token>`` where marked):

* ``PUT /v1/vehicles/{vehicle_id}/batches/{batch_id}`` (vehicle token of that vehicle): body
  is one Data Collector batch (Parquet bytes). ``201 stored`` once the batch is durable,
  ``200 duplicate`` for the same id and bytes again, ``409`` for the same id with other bytes,
  ``413`` over the size limit, ``422`` invalid (the detail says why), ``401``/``403`` for a
  missing, wrong or revoked token or another vehicle's path.
* ``GET /v1/models/latest``: the newest version's signed metadata; ``404`` before the first.
* ``GET /v1/models/{version}/files/{name}``: one file of a published version (open to the
  fleet: the signed metadata protects it).
* ``GET /v1/admin/vehicles``, ``POST /v1/admin/vehicles/{id}`` (returns the new token once),
  ``DELETE /v1/admin/vehicles/{id}``, ``GET /v1/admin/batches``, ``GET /v1/admin/stats``
  (administrator token).
* ``GET /healthz``.

A refused batch's JSON body carries ``"refused": true`` beside the ``detail``, so a client can
tell a batch that will never be accepted from any other failure (which it retries).
(No ``from __future__ import annotations`` here: FastAPI resolves the dependency annotations
of the nested handlers at run time.)
"""

import asyncio
from typing import Annotated, Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

import raccon
from raccon.fleet.db import ROLE_ADMIN, ROLE_VEHICLE, FleetDBError, Principal
from raccon.fleet.service import BatchConflict, Fleet, StoreDamaged
from raccon.fleet.validate import BatchInvalid

_bearer = HTTPBearer(auto_error=False)


def refused(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail, "refused": True}, status_code=status)


def create_app(fleet: Fleet, max_uploads: int = 16) -> FastAPI:
    """The API over one :class:`Fleet` (the caller owns and closes it).

    At most ``max_uploads`` upload bodies are held at once (the others wait their turn), so
    memory stays below about ``2 x max_uploads x`` the batch size limit however many
    clients send at once."""
    app = FastAPI(title="raccon fleet service", version=raccon.__version__,
                  description="Vehicles upload Data Collector logs and download signed "
                              "model bundles.")
    app.state.fleet = fleet
    slots = asyncio.Semaphore(max_uploads)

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
            return refused(413, f"batch of {declared} bytes is over the limit of {cap}")
        async with slots:
            buf = bytearray()
            async for chunk in request.stream():
                if len(buf) + len(chunk) > cap:
                    return refused(413, f"batch is over the limit of {cap} bytes")
                buf += chunk
            data = bytes(buf)
            del buf
            try:
                res = await run_in_threadpool(fleet.store_batch, vehicle_id, batch_id, data)
            except BatchInvalid as err:
                return refused(422, f"invalid batch: {err}")
            except BatchConflict as err:
                return refused(409, str(err))
        body = {"status": res.status, "batch_id": batch_id, "rows": res.record.rows,
                "sha256": res.record.sha256}
        return JSONResponse(body, status_code=201 if res.status == "stored" else 200)

    @app.get("/v1/models/latest")
    def latest() -> JSONResponse:
        try:
            doc = fleet.latest_metadata()
        except StoreDamaged as err:
            raise HTTPException(503, str(err)) from None
        if doc is None:
            raise HTTPException(404, "no model version is published yet")
        return JSONResponse(doc)

    @app.get("/v1/models/{version}/files/{name}")
    def model_file(version: int, name: str) -> FileResponse:
        path = fleet.model_file(version, name)
        if path is None:
            raise HTTPException(404, f"version {version} has no file {name!r}")
        return FileResponse(path, media_type="application/octet-stream")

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


def serve(fleet: Fleet, host: str = "127.0.0.1", port: int = 8750,
          log_level: str = "warning", ssl_certfile: str | None = None,
          ssl_keyfile: str | None = None, max_uploads: int = 16) -> None:
    """Run the API under uvicorn until interrupted (HTTPS when given a certificate and key:
    tokens travel in the clear otherwise, so serve plain HTTP on loopback or behind a TLS
    proxy only)."""
    import uvicorn

    uvicorn.run(create_app(fleet, max_uploads), host=host, port=port, log_level=log_level,
                timeout_graceful_shutdown=5, ssl_certfile=ssl_certfile,
                ssl_keyfile=ssl_keyfile)
