"""Compiled solver parts: CasADi functions generated as C, compiled once per machine into a shared cache.

Both compiled parts of the OCP come from here: the compiled Jacobian (``agents.solvers.compiled_jacobian``) and the
``sqp-native`` library (``agents.sqp``). Each is keyed by a hash of everything it is made from, built under a
file lock (the agents of a run start together: one compiles, the others wait and then load it) in a temporary
folder of the cache, and moved into place atomically, so a reader sees no library or a whole one.
"""

from __future__ import annotations

import fcntl
import logging
import os
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

COMPILER_FLAGS = ("-O1", "-fPIC", "-shared")  # of every library the OCP compiles (part of each cache key)


class CompileError(RuntimeError):
    """No library: the compiler is missing or refused the generated code (the message has its error)."""


def cache_dir() -> Path:
    """Where compiled solver parts live: ``$EDMPC_CACHE``, else ``~/.cache/edmpc-sil``."""
    return Path(os.environ.get("EDMPC_CACHE") or Path.home() / ".cache" / "edmpc-sil")


@contextmanager
def build_lock(lib: Path) -> Iterator[None]:
    """Held while ``lib`` is built: another process building the same key waits here (check again inside)."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    with open(lib.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def compile_library(lib: Path, functions: Sequence[ca.Function], *, sources: Sequence[Path] = (),
                    args: Sequence[str] = ()) -> None:
    """Generate ``functions`` as one C file, compile it with ``sources`` (``$CC``, else gcc, with
    :data:`COMPILER_FLAGS` and then ``args``) and move the library to ``lib``.

    Raises:
        CompileError: the compiler is missing or failed.
    """
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        generated = Path(tmp) / "functions.c"
        gen = ca.CodeGenerator(generated.name, {"with_header": False})
        for fn in functions:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        out = Path(tmp) / lib.name
        cmd = [os.environ.get("CC", "gcc"), *COMPILER_FLAGS, *map(str, sources), str(generated), *args, "-o", str(out)]
        try:
            subprocess.run(cmd, check=True, capture_output=True, text=True)
        except (OSError, subprocess.CalledProcessError) as exc:
            raise CompileError(str(getattr(exc, "stderr", None) or exc).strip()) from None
        os.replace(out, lib)  # atomic: a reader sees no library or a whole one
    log.info("compiled %s in %.1f s", lib.name, time.perf_counter() - t0)


def save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as ``path`` (.npz), moved into place whole."""
    staged = path.with_name(f".{path.name}.{os.getpid()}")
    with open(staged, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(staged, path)


__all__ = ["COMPILER_FLAGS", "CompileError", "build_lock", "cache_dir", "compile_library", "save_arrays"]
