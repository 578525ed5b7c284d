"""Checks of output paths before any work is done: an error names the path, and nothing is half-written."""

from __future__ import annotations

import contextlib
import json
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from companion.errors import CompanionError

__all__ = ["check_distinct_outputs", "check_output_dir", "check_output_file", "json_text", "keep_mode",
           "rename_target", "replace_atomic", "write_text_atomic", "writes_in_place"]


def _parent_writable(p: Path) -> None:
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise CompanionError(f"{p}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CompanionError(f"{p}: cannot write in {parent}")


def check_output_file(path: str | os.PathLike[str], *, force: bool = True,
                      inputs: Iterable[str | os.PathLike[str] | None] = (), atomic: bool = False) -> Path:
    """``path`` may be written: not a directory, not one of ``inputs``, (unless ``force``) not an existing
    file, and writable: itself when it exists (``/dev/null`` included), else its directory; with ``atomic``
    (written to ``path.partial`` and renamed, see ``replace_atomic``) the directory of the file a symlink
    points to, and /dev/null and the like themselves (they are written in place)."""
    p = Path(path)
    for i in inputs:
        if i is not None and Path(i).exists() and p.exists() and p.resolve() == Path(i).resolve():
            raise CompanionError(f"{p}: is the input being read; write the output elsewhere")
    if p.is_dir():
        raise CompanionError(f"{p}: is a directory (give a file name)")
    if p.exists() and not force:
        raise CompanionError(f"{p}: already exists (use --force to overwrite)")
    if p.exists() and (not atomic or writes_in_place(p)):  # a device or a FIFO (/dev/null) is written in place
        if not os.access(p, os.W_OK):
            raise CompanionError(f"{p}: not writable")
        return p
    _parent_writable(rename_target(p) if atomic else p)
    return p


def check_distinct_outputs(named: Iterable[tuple[str, Path]], dirs: Iterable[tuple[str, Path]] = ()) -> None:
    """No two outputs (``(flag, path)`` pairs) are the same file: the later one would overwrite the earlier.
    No output file is an output folder (``dirs``) or a folder above one either: writing the file would make
    the folder impossible to create, after the work is done. A ``CompanionError`` names the file and both
    flags."""
    from companion.errors import CompanionError

    seen: dict[Path, str] = {}
    for flag, path in named:
        key = path.resolve()
        if key in seen:
            raise CompanionError(f"{path}: named for two outputs ({seen[key]}, {flag}); give each its own file")
        seen[key] = flag
    for dflag, d in dirs:
        dkey = d.resolve()
        for key, flag in seen.items():
            if key == dkey or key in dkey.parents:
                what = "the folder" if key == dkey else "a folder above the folder"
                raise CompanionError(f"{key}: named for two outputs ({flag}, and {what} of {dflag}); "
                                     "give each its own path")


def check_output_dir(path: str | os.PathLike[str]) -> Path:
    """``path`` is, or can be created as, a writable directory."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CompanionError(f"{p}: exists and is not a directory")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise CompanionError(f"{p}: cannot write in it")
        return p
    q = p
    while not q.exists():  # the nearest existing ancestor must be a writable directory
        q = q.parent
    if not q.is_dir():
        raise CompanionError(f"{p}: {q} is not a directory")
    if not os.access(q, os.W_OK | os.X_OK):
        raise CompanionError(f"{p}: cannot create it in {q}")
    return p


def writes_in_place(path: str | os.PathLike[str]) -> bool:
    """An existing output that must be written in place, never replaced by a rename: a device or a FIFO
    (``/dev/null``), or anything named under /dev or /proc (``/dev/stdout`` redirected to a file)."""
    p = Path(path)
    return p.exists() and (not p.is_file() or str(p).startswith(("/dev/", "/proc/")))


def rename_target(path: str | os.PathLike[str]) -> Path:
    """Where a partial-then-rename write of ``path`` lands: the file a symlink points to (the link stays a
    link), else ``path`` itself."""
    p = Path(path)
    return Path(os.path.realpath(p)) if p.is_symlink() else p


def keep_mode(old: Path, new: Path) -> None:
    """Give ``new`` the permission bits of ``old`` when ``old`` exists (a 0600 output stays 0600)."""
    with contextlib.suppress(FileNotFoundError):
        os.chmod(new, stat.S_IMODE(os.stat(old).st_mode))


def json_text(obj: Any, indent: int | None = 1) -> str:
    """Strict JSON (RFC 8259) for a ``--json`` output: a NaN or infinite float (a recall over no sleeves)
    is ``null``; Python's default ``NaN`` / ``Infinity`` are not JSON and other readers refuse them."""
    from companion.camera.mcap_writer import to_jsonable  # (non-finite floats -> None)

    return json.dumps(to_jsonable(obj), indent=indent, allow_nan=False)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path.partial``, flush it to disk and rename it over ``path``: a reader sees the
    old file or the whole new one, never a half-written one (see ``replace_atomic``: /dev/null is written in
    place, a symlink's target is replaced, the old file's permissions are kept). An OS error (disk full,
    read-only, a missing directory) is one ``CompanionError`` naming ``path``, and no ``.partial`` is left."""

    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            if tmp.is_file():
                os.fsync(f.fileno())

    return replace_atomic(path, write)


def replace_atomic(path: str | os.PathLike[str], write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` writes the whole output to ``path.partial``, which is then renamed over ``path`` (a plot,
    a binary file); an OS error is one ``CompanionError`` naming ``path``, and no ``.partial`` is left.
    An output that ``writes_in_place`` (/dev/null) gets ``write(path)``; for a symlink the partial file lies
    beside its target and replaces the target; the replaced file's permission bits are kept."""
    p = Path(path)
    if writes_in_place(p):
        try:
            write(p)
        except OSError as err:
            raise CompanionError(f"{p}: cannot write: {err.strerror or err}") from err
        return p
    target = rename_target(p)
    tmp = target.with_name(target.name + ".partial")
    try:
        write(tmp)
        keep_mode(target, tmp)
        os.replace(tmp, target)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise CompanionError(f"{p}: cannot write: {err.strerror or err}") from err
    return p
