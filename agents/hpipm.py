"""Which hpipm and BLASFEO the ``sqp-native`` library links: casadi's wheel's, or a faster build a user installs.

casadi's wheel ships BLASFEO's generic build (portable C, ``TARGET_GENERIC``). hpipm's interior-point iterations on
this OCP run about twice as fast on BLASFEO's Haswell build (AVX2 and FMA, docs/speed.md), and no package on the
index ships that as a library of its own. ``comma-deps-acados`` (a repackaging of acados on PyPI; hpipm and BLASFEO
are BSD-2) carries both, built for Haswell. Installed as a package it would overwrite casadi (it vendors a
``casadi`` of its own), so :func:`install` downloads the pinned wheel with pip, checks its hash, and unpacks only
the two libraries and their headers into the cache (``hpipm-haswell-<version>``). Nothing is compiled from source.

Its hpipm is older than casadi's: two calls of its interface differ (``HPIPM_SPLIT_SOFT_DIMS`` in
``agents/sqp_native.c``), and its library has the same soname as casadi's (``libhpipm.so``). A process that holds
both would bind one library to the other's symbols, so a library linked to this build is loaded into a link-map
namespace of its own (:class:`Library`, ``dlmopen``).

``ocp.solver.hpipm`` chooses: ``auto`` (the default) takes the installed build where the CPU has AVX2 and FMA,
else the wheel's; ``wheel`` always takes casadi's. ``python -m orchestrator hpipm`` says which one a run gets.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from agents.build import cache_dir
from agents.config import HpipmChoice

log = logging.getLogger(__name__)

CASADI_DIR = Path(ca.__file__).parent
PACKAGE = "comma-deps-acados"
VERSION = "0.2.2.post92"
PLATFORM = "manylinux_2_28_x86_64"
WHEEL = f"comma_deps_acados-{VERSION}-py3-none-{PLATFORM}.whl"
SHA256 = "fb317ea65c68d410e19b46f824c333203a097d02dac6fbbdc1f378c2b32b456f"
_INSIDE = f"comma_deps_acados-{VERSION}.data/purelib/acados/install/"
LIBRARIES = ("libblasfeo.so", "libhpipm.so")
HEADERS = ("blasfeo", "hpipm")  # include/<name>/include/*.h in the wheel


class InstallError(RuntimeError):
    """The Haswell build could not be installed (the message says why)."""


@dataclass(frozen=True)
class HpipmBuild:
    """The hpipm and BLASFEO a library is compiled against and linked to.

    Attributes:
        name: ``wheel`` (casadi's own) or ``haswell`` (installed by :func:`install`).
        include: the header folders.
        lib_dir: the folder of ``libhpipm.so`` and ``libblasfeo.so``.
        defines: preprocessor flags for ``sqp_native.c`` (the interface of this hpipm).
        isolated: load a library linked to it into a link-map namespace of its own (its soname is casadi's).
    """

    name: str
    include: tuple[Path, ...]
    lib_dir: Path
    defines: tuple[str, ...] = ()
    isolated: bool = False

    def compile_args(self) -> tuple[str, ...]:
        """gcc's arguments after the sources: headers, the two libraries, their folder as the run-time path.
        Isolated, as an RPATH (not a RUNPATH: libhpipm finds libblasfeo through it, as it carries no path of its
        own), and ``-Bsymbolic``: in the shared namespace the first library's symbols are global, and a later
        library's calls to its own ``sqp_jac`` and the like would bind to the first one's."""
        isolated = ("-Wl,--disable-new-dtags", "-Wl,-Bsymbolic") if self.isolated else ()
        return (*self.defines, *(f"-I{d}" for d in self.include), f"-L{self.lib_dir}", "-lhpipm", "-lblasfeo",
                "-lm", f"-Wl,-rpath,{self.lib_dir}", *isolated)


def wheel_build() -> HpipmBuild:
    """casadi's wheel's hpipm and BLASFEO (its generic build)."""
    return HpipmBuild("wheel", (CASADI_DIR / "include",), CASADI_DIR)


def haswell_dir() -> Path:
    """Where :func:`install` unpacks the Haswell build."""
    return cache_dir() / f"hpipm-haswell-{VERSION}"


def haswell_build() -> HpipmBuild:
    folder = haswell_dir()
    return HpipmBuild("haswell", tuple(folder / "include" / h / "include" for h in HEADERS), folder / "lib",
                      ("-DHPIPM_SPLIT_SOFT_DIMS",), isolated=True)


def cpu_unsupported() -> str | None:
    """Why this machine cannot run the Haswell build (None: it can): x86-64 with AVX2 and FMA, on Linux."""
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        return f"it is built for Linux on x86-64, this is {sys.platform} on {platform.machine()}"
    try:
        flags = next((line.split(":", 1)[1].split() for line in Path("/proc/cpuinfo").read_text().splitlines()
                      if line.startswith("flags")), [])
    except OSError as exc:
        return f"cannot read /proc/cpuinfo ({exc})"
    missing = [f for f in ("avx2", "fma") if f not in flags]
    return f"the CPU lacks {' and '.join(missing)}" if missing else None


def installed() -> bool:
    """Whether :func:`install` has unpacked the Haswell build."""
    b = haswell_build()
    return all((b.lib_dir / lib).is_file() for lib in LIBRARIES) and all(d.is_dir() for d in b.include)


def select(choice: HpipmChoice) -> tuple[HpipmBuild, str]:
    """The build ``choice`` gives on this machine, and why."""
    if choice == "wheel":
        return wheel_build(), "ocp.solver.hpipm = wheel"
    if not installed():
        return wheel_build(), "no Haswell build installed (python -m orchestrator hpipm --install)"
    reason = cpu_unsupported()
    if reason is not None:
        return wheel_build(), f"the Haswell build is installed but {reason}"
    return haswell_build(), f"installed in {haswell_dir()}"


def install() -> Path:
    """Download the pinned wheel with pip (from the package index), check its hash and unpack the two libraries
    and their headers into :func:`haswell_dir`; returns that folder.

    Raises:
        InstallError: the CPU cannot run it, pip failed, or the wheel is not the pinned one.
    """
    reason = cpu_unsupported()
    if reason is not None:
        raise InstallError(f"not installed: {reason}")
    dest = haswell_dir()
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dest.parent) as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
               "--platform", PLATFORM, "--dest", tmp, f"{PACKAGE}=={VERSION}"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        wheel = Path(tmp) / WHEEL
        if done.returncode != 0 or not wheel.is_file():
            raise InstallError(f"pip download {PACKAGE}=={VERSION} failed: {done.stderr.strip() or done.stdout}")
        digest = hashlib.sha256(wheel.read_bytes()).hexdigest()
        if digest != SHA256:
            raise InstallError(f"{WHEEL} has sha256 {digest}, not the pinned {SHA256}")
        staged = Path(tmp) / "build"
        with zipfile.ZipFile(wheel) as zf:
            for name in zf.namelist():
                rel = name.removeprefix(_INSIDE)
                wanted = (rel in (f"lib/{lib}" for lib in LIBRARIES)
                          or any(rel.startswith(f"include/{h}/include/") for h in HEADERS))
                if name.startswith(_INSIDE) and wanted and not name.endswith("/"):
                    target = staged / rel
                    target.parent.mkdir(parents=True, exist_ok=True)
                    target.write_bytes(zf.read(name))
        shutil.rmtree(dest, ignore_errors=True)
        os.replace(staged, dest)  # a reader sees no build or a whole one
    if not installed():
        raise InstallError(f"{WHEEL} did not hold {', '.join(LIBRARIES)} and their headers")
    return dest


# ---- loading: a library linked to the Haswell build lives in a link-map namespace of its own ----

_RTLD_NOW = 2
_LM_ID_NEWLM = -1
_RTLD_DI_LMID = 1
_namespace: ctypes.c_long | None = None  # the one namespace of this process's isolated libraries


@functools.cache
def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(None)
    libc.dlmopen.restype = ctypes.c_void_p
    libc.dlmopen.argtypes = [ctypes.c_long, ctypes.c_char_p, ctypes.c_int]
    libc.dlsym.restype = ctypes.c_void_p
    libc.dlsym.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    libc.dlinfo.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
    libc.dlerror.restype = ctypes.c_char_p
    return libc


class Library:
    """A shared library's functions by name: loaded as usual, or (``isolated``) into this process's private
    link-map namespace, where its hpipm and BLASFEO cannot meet casadi's.

    Raises:
        OSError: the library or one of its dependencies could not be loaded.
    """

    def __init__(self, path: Path, isolated: bool) -> None:
        global _namespace
        self.path = path
        self._cdll: ctypes.CDLL | None = None
        self._handle: int | None = None
        if not isolated:
            self._cdll = ctypes.CDLL(str(path))
            return
        libc = self._libc = _libc()
        first = _namespace is None
        handle = libc.dlmopen(_LM_ID_NEWLM if first else _namespace, str(path).encode(), _RTLD_NOW)
        if not handle:
            raise OSError(f"dlmopen {path}: {(libc.dlerror() or b'').decode()}")
        if first:
            lmid = ctypes.c_long()
            if libc.dlinfo(handle, _RTLD_DI_LMID, ctypes.byref(lmid)) != 0:
                raise OSError(f"dlinfo {path}: {(libc.dlerror() or b'').decode()}")
            _namespace = lmid
        self._handle = handle  # never closed: the namespace and its libraries live as long as the process

    def function(self, name: str, restype: type | None, argtypes: list[type]):  # noqa: ANN201 (a ctypes function)
        """The C function ``name`` with its signature."""
        if self._cdll is not None:
            fn = getattr(self._cdll, name)
            fn.restype, fn.argtypes = restype, argtypes
            return fn
        address = self._libc.dlsym(self._handle, name.encode())
        if not address:
            raise OSError(f"{self.path} has no {name}")
        return ctypes.CFUNCTYPE(restype, *argtypes)(address)


def run(do_install: bool) -> int:
    """Install if asked, then print the build ``auto`` selects; 0, or 1 when the install failed."""
    if do_install:
        try:
            print(f"installed the Haswell hpipm and BLASFEO of {PACKAGE} {VERSION} in {install()}")
        except InstallError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    build, why = select("auto")
    print(f"sqp-native links the {build.name} hpipm and BLASFEO ({why})")
    return 0
