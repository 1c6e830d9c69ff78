"""C compiled at first use with the system compiler and cached per user: the one build helper
behind the compiled parts of the pipeline (the NMPC's RTI step in :mod:`core.control.codegen`,
the A* search in :mod:`core.planning.astar`, the EGO optimiser's cost in :mod:`core.planning.ego`,
the frontier's relative mode, the map's k-NN search and neighbourhood gather and the fan render
in :mod:`core.perception`, the simulator's acoustic model and Embree read-out in :mod:`sim`).
Every caller has an interpreted fallback, taken when :class:`CodegenError` says the compiled code
is not available.

Cache: shared libraries live in ``$TILTSCAN_CACHE_DIR``, else ``$XDG_CACHE_HOME/tiltscan``, else
``~/.cache/tiltscan`` (never inside the repository), named by a SHA-256 of everything that
determines the binary (C source, flags, compiler version, CasADi version and location, machine),
so a changed source compiles anew and an unchanged one loads in milliseconds. A library is
written under a temporary name and renamed into place, so concurrent processes never load half a
file. The compiler is ``$CC`` if set, else ``gcc``, else ``cc``.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Generic, TypeVar

import casadi as ca

__all__ = [
    "CFLAGS",
    "CodegenError",
    "CompiledPart",
    "build_shared_library",
    "cache_dir",
    "find_compiler",
    "load_c_function",
    "load_library",
]

CFLAGS = ("-O2", "-fPIC", "-shared", "-std=c99")
"""-O2 only: -O3 -march=native measured no faster on the generated code here, and a portable
binary stays valid if the cache directory is shared between machines."""

_lock = threading.Lock()
_T = TypeVar("_T")


class CodegenError(RuntimeError):
    """Compiled code is not available: no compiler, a failed build, a missing library, or a
    compiled result that disagrees with the interpreted one. The message says which."""


def cache_dir() -> Path:
    """The per-user directory of compiled libraries (created on demand)."""
    env = os.environ.get("TILTSCAN_CACHE_DIR")
    if env:
        root = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = (Path(xdg) if xdg else Path.home() / ".cache") / "tiltscan"
    return root / "codegen"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` (which must exist), else gcc, else cc; None when none."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("gcc") or shutil.which("cc")


@lru_cache(maxsize=8)
def _compiler_id(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30)
        return (out.stdout or out.stderr).splitlines()[0] if (out.stdout or out.stderr) else compiler
    except (OSError, subprocess.SubprocessError):
        return compiler


def build_shared_library(
    source: str,
    *,
    name: str,
    include_dirs: tuple[str, ...] = (),
    library_dirs: tuple[str, ...] = (),
    libraries: tuple[str, ...] = (),
    timeout_s: float = 300.0,
    rebuild: bool = False,
) -> Path:
    """Compile C ``source`` into a shared library in :func:`cache_dir` (or find it there, unless
    ``rebuild``) and return its path. Raises :class:`CodegenError` with the compiler's message."""
    compiler = find_compiler()
    if compiler is None:
        raise CodegenError("no C compiler found (set CC, or install gcc)")
    link = [f"-I{d}" for d in include_dirs] + [f"-L{d}" for d in library_dirs]
    link += [f"-Wl,-rpath,{d}" for d in library_dirs] + [f"-l{lib}" for lib in libraries]
    key_text = "\n".join(
        [
            source,
            " ".join(CFLAGS),
            " ".join(link),
            _compiler_id(compiler),
            ca.__version__,  # type: ignore[attr-defined]  # casadi's stubs omit __version__
            platform.machine(),
            platform.system(),
        ]
    )
    digest = hashlib.sha256(key_text.encode()).hexdigest()[:20]
    directory = cache_dir()
    target = directory / f"{name}-{digest}.so"
    if target.is_file() and not rebuild:
        return target
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CodegenError(f"cache directory {directory} is not usable ({exc})") from None
    with tempfile.TemporaryDirectory(prefix="build-", dir=directory) as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(source, encoding="utf-8")
        out = Path(tmp) / f"{name}.so"
        cmd = [compiler, *CFLAGS, str(c_file), "-o", str(out), *link, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except (OSError, subprocess.SubprocessError) as exc:
            raise CodegenError(f"compiler {compiler} could not run ({exc})") from None
        if proc.returncode != 0 or not out.is_file():
            raise CodegenError(f"compiling {name} failed: {proc.stderr.strip()[:2000]}")
        os.replace(out, target)  # atomic: another process sees the whole file or none
    return target


def load_library(build: Callable[[bool], Path], load: Callable[[Path], _T]) -> _T:
    """``load(build(False))``; if a cached library will not load (damaged, or built against
    something that moved), build it once more and retry. Raises :class:`CodegenError`."""
    with _lock:
        path = build(False)
        try:
            return load(path)
        except (OSError, RuntimeError):
            path = build(True)
            try:
                return load(path)
            except (OSError, RuntimeError) as exc:
                raise CodegenError(f"loading {path.name} failed ({exc})") from None


def load_c_function(*, package: str, source: str, library: str, symbol: str, restype: Any, argtypes: list[Any]) -> Any:
    """The ctypes function ``symbol`` of the C file ``source`` shipped in ``package``, compiled as
    ``library`` (or loaded from the cache) through :func:`build_shared_library` and
    :func:`load_library`, with its ``restype`` and ``argtypes`` set. Raises :class:`CodegenError`."""
    text = resources.files(package).joinpath(source).read_text(encoding="utf-8")
    lib = load_library(
        lambda rebuild: build_shared_library(text, name=library, rebuild=rebuild),
        lambda path: ctypes.CDLL(str(path)),
    )
    try:
        fn = getattr(lib, symbol)
    except AttributeError as exc:
        raise CodegenError(f"{lib._name}: missing symbol ({exc})") from None
    fn.restype = restype
    fn.argtypes = argtypes
    return fn


class CompiledPart(Generic[_T]):
    """A module's compiled part, loaded once per process.

    ``load`` builds and loads it (usually :func:`load_c_function`), raising :class:`CodegenError`
    when it cannot; :meth:`get` calls it the first time it is asked for (under a lock) and then
    returns what it gave, or None, and the caller runs its interpreted fallback. ``fallback``
    names that fallback: it is logged once as a warning to ``logger``, with the reason."""

    def __init__(self, load: Callable[[], _T], *, fallback: str | None = None, logger: Any = None) -> None:
        self._load = load
        self._fallback = fallback
        self._logger = logger
        self._lock = threading.Lock()
        self._decided = False
        self._value: _T | None = None
        self._error: str | None = None

    def get(self) -> _T | None:
        """The compiled part (loaded the first time), or None when it cannot be had: then
        :attr:`error` says why."""
        with self._lock:
            if not self._decided:
                try:
                    self._value = self._load()
                except CodegenError as exc:
                    self._value, self._error = None, str(exc)
                    if self._fallback is not None and self._logger is not None:
                        self._logger.warning("%s: %s", self._fallback, exc)
                self._decided = True
            return self._value

    @property
    def error(self) -> str | None:
        """Why the part is not in use (None while it is, or before it was first asked for)."""
        return self._error

    @property
    def decided(self) -> bool:
        """True once the first :meth:`get` has run, whatever it gave."""
        return self._decided

    def prepare(self) -> str | None:
        """Build (or load from the cache) the part now, rather than when a loop first needs it;
        returns :attr:`error`."""
        self.get()
        return self._error

    def fresh(self) -> CompiledPart[_T]:
        """A part with the same loader and warning that has not been asked for yet (a test's
        way to see the first load again)."""
        return CompiledPart(self._load, fallback=self._fallback, logger=self._logger)
