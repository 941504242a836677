"""``wmmd bench telemetry`` (placeholder)."""

from __future__ import annotations

import argparse


def add_parser(bench_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``telemetry`` on the ``wmmd bench`` sub-parser."""
    del bench_subparsers
