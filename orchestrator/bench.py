"""Benchmarks (placeholder until the speed issue lands)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bench`` options."""


def run(ns: argparse.Namespace) -> int:
    """Run the benchmarks."""
    raise NotImplementedError
