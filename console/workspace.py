"""The console's workspace: the one folder in which a pilot's file names are read and written.

A pilot gives file names from a browser, and the console often runs as root: without a fence a
"Save config" could overwrite any file on the machine, and a "Load scenario" could tell whether
any file exists and show its first bytes in a parse error. :class:`Workspace` turns a name the
pilot gave into a path inside one folder, or refuses it with a :class:`WorkspaceError`
(a ``ValueError``) naming the name and the workspace:

- a name is taken relative to the workspace; absolute names, ``~``, NUL and other control
  characters, and over-long names are refused from the text alone;
- the name is then resolved (symbolic links followed, ``..`` applied) and must lie inside the
  workspace. A refusal says only that it does not, in the same words whether or not something
  exists out there: nothing outside is read, stat'ed or named beyond what the pilot typed;
- each kind of file has its suffix (:data:`KINDS`: configs and scenarios ``.toml``, recordings
  ``.mcap``), checked on the name given and on the file it leads to;
- :meth:`Workspace.reading` wants an existing regular file; :meth:`Workspace.writing` never
  replaces an existing file unless the caller confirms with ``overwrite=True``
  (:class:`WorkspaceFileExists` otherwise), and creates a new one exclusively, so that two
  writers cannot both take the same name.

The fence is against names: a pilot cannot make links. Someone with a shell on the machine who
swaps a link inside the workspace between the check and the write is not in its scope (give the
console a workspace of its own).

The command line's own options (``tiltscan run --out``, ``--scenario``, ``--replay``) are the
user's shell and are not fenced; only what a pilot asks for through the console goes through here.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path, PurePosixPath
from typing import Any

__all__ = ["KINDS", "MAX_NAME_BYTES", "MAX_PATH_CHARS", "Workspace", "WorkspaceError", "WorkspaceFileExists"]

KINDS: dict[str, str] = {"config": ".toml", "scenario": ".toml", "recording": ".mcap"}  # kind -> suffix
MAX_NAME_BYTES = 255  # one folder or file name, encoded (Linux's NAME_MAX)
MAX_PATH_CHARS = 1024  # the whole name as given

_SHOWN_CHARS = 80  # how much of a refused name a message repeats


class WorkspaceError(ValueError):
    """A file name refused by the workspace, or a workspace file that cannot be used; the
    message names the file (as the pilot gave it) and the workspace."""


class WorkspaceFileExists(WorkspaceError):
    """The file to be written exists already: ask again with ``overwrite=True`` to replace it.
    ``path``: the file (inside the workspace); ``name``: the name as the pilot gave it."""

    def __init__(self, message: str, *, path: Path, name: str):
        super().__init__(message)
        self.path = path
        self.name = name


def _shown(text: str) -> str:
    """``text`` quoted for a message, escapes visible, cut to a readable length."""
    if len(text) > _SHOWN_CHARS:
        return repr(text[:_SHOWN_CHARS]) + f"... ({len(text)} characters)"
    return repr(text)


class Workspace:
    """The folder ``root`` (made, with its parents, when ``create``). Every name a pilot gives is
    resolved inside it or refused (see :mod:`console.workspace`)."""

    def __init__(self, root: str | os.PathLike[str], *, create: bool = False):
        if not isinstance(root, (str, os.PathLike)) or str(root) == "":
            raise WorkspaceError(f"workspace: must be a folder name, got {root!r}")
        self.root = Path(root).expanduser().resolve()
        if self.root.exists() and not self.root.is_dir():
            raise WorkspaceError(f"workspace {self.root}: is not a folder")
        if create:
            self.create()

    def create(self) -> None:
        """Make the folder (and its parents) if it is missing."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise WorkspaceError(f"workspace {self.root}: cannot create it ({exc.strerror or exc})") from None

    def __repr__(self) -> str:
        return f"Workspace({str(self.root)!r})"

    def relative(self, path: str | os.PathLike[str]) -> str:
        """``path`` (inside the workspace) as a name relative to it, for messages."""
        return Path(path).relative_to(self.root).as_posix()

    # -- checks --------------------------------------------------------------------------------

    def resolve(self, name: Any, *, kind: str, what: str | None = None) -> Path:
        """The absolute path ``name`` leads to inside the workspace (it may not exist yet), or
        :class:`WorkspaceError`. ``kind``: one of :data:`KINDS` (its suffix is required);
        ``what``: the action, at the head of a message (default: the kind's)."""
        if kind not in KINDS:
            raise ValueError(f"kind: must be one of {tuple(KINDS)}, got {kind!r}")
        what = what or f"{kind} file"
        suffix = KINDS[kind]
        if isinstance(name, os.PathLike) and not isinstance(name, (str, bytes)):
            name = os.fspath(name)
        if not isinstance(name, str):
            raise WorkspaceError(f"{what}: the file name must be text, got {type(name).__name__}")
        shown = _shown(name)
        if name.strip() == "":
            raise WorkspaceError(f"{what}: no file name given (a {suffix} file in the workspace {self.root})")
        bad = next((c for c in name if ord(c) < 32 or ord(c) == 127), None)
        if bad is not None:
            raise WorkspaceError(f"{what}: the file name {shown} contains the control character {bad!r}")
        if len(name) > MAX_PATH_CHARS:
            raise WorkspaceError(f"{what}: the file name {shown} is longer than {MAX_PATH_CHARS} characters")
        try:
            parts = [os.fsencode(p) for p in PurePosixPath(name).parts]
        except UnicodeError:
            raise WorkspaceError(f"{what}: the file name {shown} cannot be encoded as a file name") from None
        if any(len(p) > MAX_NAME_BYTES for p in parts):
            raise WorkspaceError(f"{what}: a folder or file name in {shown} is longer than {MAX_NAME_BYTES} bytes")
        if os.path.isabs(name):
            raise WorkspaceError(
                f"{what}: {shown} is an absolute path; give a name relative to the workspace {self.root}"
            )
        if name.startswith("~"):
            raise WorkspaceError(
                f"{what}: {shown} starts with ~, which is not expanded; give a name relative to the "
                f"workspace {self.root}"
            )
        if PurePosixPath(name).suffix != suffix:
            raise WorkspaceError(f"{what}: the file name must end in {suffix}, as in name{suffix}; got {shown}")
        outside = WorkspaceError(
            f"{what}: {shown} is outside the workspace {self.root}; give a name inside it "
            f"(relative to it, e.g. {kind}s/name{suffix})"
        )
        normal = os.path.normpath(name)
        if normal == ".." or normal.startswith("../"):  # climbs out before any link is looked at
            raise outside
        # resolve, then check: symbolic links are followed and '..' applied the way the system
        # would, so a link inside the workspace that leads out is refused like '../x'
        # (a link loop is left unresolved here, inside, and fails when the file is opened)
        path = Path(os.path.realpath(self.root / name))
        if path == self.root or not path.is_relative_to(self.root):
            raise outside
        if path.suffix != suffix:
            raise WorkspaceError(f"{what}: {shown} leads to {self.relative(path)!r}, which does not end in {suffix}")
        return path

    def reading(self, name: Any, *, kind: str, what: str | None = None) -> Path:
        """The existing regular file ``name`` leads to inside the workspace, or
        :class:`WorkspaceError` (outside it, missing, a folder, or cannot be read)."""
        what = what or f"{kind} file"
        path = self.resolve(name, kind=kind, what=what)
        rel = self.relative(path)
        try:
            st = os.stat(path)
        except FileNotFoundError:
            raise WorkspaceError(f"{what}: no file {rel!r} in the workspace {self.root}") from None
        except OSError as exc:
            raise WorkspaceError(f"{what}: {rel!r} in the workspace cannot be read ({exc.strerror or exc})") from None
        if not stat.S_ISREG(st.st_mode):
            raise WorkspaceError(f"{what}: {rel!r} in the workspace {self.root} is not a file")
        if not os.access(path, os.R_OK):
            raise WorkspaceError(f"{what}: {rel!r} in the workspace cannot be read (permission denied)")
        return path

    def writing(self, name: Any, *, kind: str, overwrite: bool = False, what: str | None = None) -> Path:
        """The file ``name`` leads to inside the workspace, ready to be written: its folders
        made. A new file is created here, empty and exclusively; an existing one raises
        :class:`WorkspaceFileExists` unless ``overwrite`` (the caller's explicit confirmation),
        and is then left for the caller to replace. Anything that is not a regular file is
        never written. Returns the absolute path."""
        if not isinstance(overwrite, bool):
            raise ValueError(f"overwrite: must be True or False, got {overwrite!r}")
        what = what or f"{kind} file"
        path = self.resolve(name, kind=kind, what=what)
        rel = self.relative(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            folder = self.relative(path.parent)
            raise WorkspaceError(
                f"{what}: cannot create the folder {folder!r} in the workspace {self.root} ({exc.strerror or exc})"
            ) from None
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666)
        except FileExistsError:
            pass
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise WorkspaceError(f"{what}: {rel!r} in the workspace is a symbolic link loop") from None
            raise WorkspaceError(
                f"{what}: cannot create {rel!r} in the workspace {self.root} ({exc.strerror or exc})"
            ) from None
        else:
            os.close(fd)
            return path
        try:
            st = os.lstat(path)
        except OSError as exc:
            raise WorkspaceError(f"{what}: cannot write {rel!r} in the workspace ({exc.strerror or exc})") from None
        if not stat.S_ISREG(st.st_mode):
            raise WorkspaceError(f"{what}: {rel!r} in the workspace {self.root} is not a file; choose another name")
        if not overwrite:
            raise WorkspaceFileExists(
                f"{what}: {rel!r} exists already in the workspace {self.root}; confirm to overwrite it, "
                f"or choose another name",
                path=path,
                name=name if isinstance(name, str) else os.fspath(name),
            )
        return path

    def discard(self, path: Path) -> None:
        """Remove a file :meth:`writing` created that the caller could not write (best effort)."""
        try:
            if path.is_relative_to(self.root) and path.is_file() and path.stat().st_size == 0:
                path.unlink()
        except OSError:
            pass

    def files(self, *, kind: str, under: str = "") -> list[str]:
        """The names (relative to the workspace) of the ``kind`` files in the folder ``under``
        and below, sorted; none when the folder does not exist. Links leading outside are left out."""
        if kind not in KINDS:
            raise ValueError(f"kind: must be one of {tuple(KINDS)}, got {kind!r}")
        base = self.root / under
        found = []
        for p in sorted(base.rglob(f"*{KINDS[kind]}")) if base.is_dir() else []:
            try:
                self.reading(p.relative_to(self.root).as_posix(), kind=kind)
            except WorkspaceError:
                continue
            found.append(p.relative_to(self.root).as_posix())
        return found
