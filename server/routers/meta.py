"""Liveness and the names users type (motions and methods, from mhit_core.names: torch-free)."""

from __future__ import annotations

from fastapi import APIRouter

from mhit_core.names import METHODS, MOTIONS

router = APIRouter()


@router.get("/healthz", tags=["meta"])
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/api/motions", tags=["meta"])
def motions() -> list[str]:
    return list(MOTIONS)


@router.get("/api/methods", tags=["meta"])
def methods() -> list[str]:
    return list(METHODS)
