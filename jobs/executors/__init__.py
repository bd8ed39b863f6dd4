"""Executors start a job's process somewhere and let the worker stop it; see base.py for the interface."""

from __future__ import annotations

from jobs.executors.base import Execution, Executor
from jobs.executors.local import LocalExecutor, LocalRunnerExecutor

EXECUTORS: dict[str, type[Executor]] = {"local": LocalExecutor, "local-runner": LocalRunnerExecutor}


def get_executor(name: str) -> Executor:
    try:
        return EXECUTORS[name]()
    except KeyError:
        raise ValueError(f"unknown executor {name!r} (choose from {', '.join(EXECUTORS)})") from None


__all__ = ["EXECUTORS", "Execution", "Executor", "LocalExecutor", "LocalRunnerExecutor", "get_executor"]
