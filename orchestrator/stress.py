"""Stress sweeps (placeholder until the stress issue lands)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``stress`` options."""


def run(ns: argparse.Namespace) -> int:
    """Run the sweep."""
    raise NotImplementedError
