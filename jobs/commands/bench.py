"""Run a benchmark. Each benchmark lives in bench/<name>.py with `add_arguments(parser)` and `run(args) -> int`,
and prints a ratio against a baseline measured in the same run (figures go to docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import bench


def _available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if not m.name.startswith("_"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True, metavar="NAME", parser_class=type(parser))
    for name in _available():
        module = importlib.import_module(f"bench.{name}")
        p = sub.add_parser(
            name, help=(module.__doc__ or "").strip().splitlines()[0] if module.__doc__ else None
        )
        module.add_arguments(p)
        p.set_defaults(_bench_module=module)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_module.run(args) or 0)
