"""What a run leaves: the recording, its journal, metrics, plots, report, run.mcap and the live views."""

from __future__ import annotations

import datetime as dt
from pathlib import Path


def stamped_folder(name: str, root: Path = Path("runs")) -> Path:
    """``root/<UTC time>-<name>``: where a command writes when no ``--out`` is given (not made here)."""
    return root / f"{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}-{name}"
