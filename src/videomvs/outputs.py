"""Output folders and files that are never corrupted, never mixed and never left half-written.

One implementation for every command that writes results (``predict``, ``fuse``, ``video``, ``convert``):

* :func:`refuse_overlap` — an output may not be, contain, or lie inside the inputs it is made from (the scene
  folder, its ``images/`` and ``depth/``; a converter's source).
* :func:`output_folder` — a context manager that yields a **temporary folder beside** ``--out``
  (``.OUT.COMMAND-tmp-XXXXXXXX``); the command writes everything there, and only when the block ends without an
  error are the outputs swapped in with renames. On an error or ``KeyboardInterrupt`` (the CLI turns SIGTERM into
  one) the temporary folder is removed and ``--out`` is untouched. A run replaces the command's outputs **as a
  whole** (a stale ``depth/NAME.png`` of an earlier, longer run disappears with the old ``depth/``); other files in
  the folder (yours, or other commands' outputs such as ``fuse --out OUT/mesh``) are kept. A marker file
  ``OUT/.videomvs-COMMAND.json`` records the run; a non-empty folder without the command's marker is refused unless
  ``overwrite`` is set.
* :func:`output_file` — the same for a single file (``video``).
* :func:`output_lock` — an ``fcntl.flock`` on ``.OUT.lock`` beside the output, held for the whole run: a second run
  into the same output fails at once. While the lock is held, temporaries of the same command left beside the output
  by a killed run (SIGKILL, power loss) are removed.
* :func:`save_npz_streamed` — ``numpy.savez_compressed`` whose large arrays are copied from raw files in chunks,
  so that a long scan is never held in memory.

Every problem the user can fix is an :class:`OutputError` (exit status 2, no traceback); OS errors while writing
(disk full, permissions) are turned into one as well.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import json
import os
import shutil
import signal
import tempfile
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from videomvs.errors import ConfigError, VideomvsError

MARKER_TEMPLATE = ".videomvs-{command}.json"
"""Name of the marker file a command writes into its output folder (records the run and its outputs)."""


class OutputError(VideomvsError):
    """An output path cannot be used (overlaps the inputs, is locked, is not ours, not writable) or writing failed."""


# ----------------------------------------------------------------------------------------------------------------
# paths
# ----------------------------------------------------------------------------------------------------------------
def absolute(path: str | os.PathLike) -> Path:
    """``path`` made absolute with symlinks resolved (also for a tail that does not exist yet)."""
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def relative_inside(out: str | os.PathLike, path: str | os.PathLike, flag: str, example: str) -> Path | None:
    """Where an extra output file (e.g. ``--rerun FILE``) lies inside ``out``: its relative path, or None when it
    lies elsewhere.

    Raises:
        ConfigError: the file is ``out`` itself (the message suggests ``out / example``).
    """
    file, folder = absolute(path), absolute(out)
    if file == folder:
        raise ConfigError(f"{flag} {path} is the output folder; give a file name such as {Path(out) / example}")
    return file.relative_to(folder) if folder in file.parents else None


def _within(path: Path, folder: Path) -> bool:
    """Whether absolute ``path`` is ``folder`` or lies inside it."""
    return path == folder or folder in path.parents


def marker_name(command: str) -> str:
    """``.videomvs-COMMAND.json``."""
    return MARKER_TEMPLATE.format(command=command)


def lock_path(out: Path) -> Path:
    """The lock file beside an output: ``PARENT/.NAME.lock``."""
    return out.parent / f".{out.name}.lock"


def temp_prefix(out: Path, command: str) -> str:
    """Name prefix of the temporary folders beside ``out`` of ``command``: ``.NAME.COMMAND-tmp-``."""
    return f".{out.name}.{command}-tmp-"


def refuse_overlap(out: str | os.PathLike, *, scene: str | os.PathLike | None = None,
                   inputs: Sequence[str | os.PathLike | None] = (), flag: str = "--out") -> None:
    """Refuse an output that would overwrite or swallow its inputs; checks paths only (nothing is read).

    Args:
        out: the output folder or file.
        scene: a scene folder: ``out`` may not be the scene, contain it, or lie in (or be) its ``images/`` or
            ``depth/``.
        inputs: other inputs (None entries are skipped): ``out`` may not be one of them or contain one.
        flag: the option name used in the message.

    Raises:
        OutputError: naming the conflict.
    """
    o = absolute(out)
    if o.parent == o:
        raise OutputError(f"{flag} {out}: the file-system root cannot be an output")
    if scene is not None:
        s = absolute(scene)
        if o == s:
            raise OutputError(f"{flag} {out} is the scene folder itself: its images/ and depth/ (the ground truth) "
                              "would be overwritten; choose another folder")
        if _within(s, o):
            raise OutputError(f"{flag} {out} contains the scene folder {scene}; choose a folder outside the scene")
        for sub in ("images", "depth"):
            if _within(o, s / sub):
                raise OutputError(f"{flag} {out} lies in the scene's {sub}/ folder ({s / sub}); choose a folder "
                                  "outside the scene's images/ and depth/")
    for inp in inputs:
        if inp is None:
            continue
        i = absolute(inp)
        if o == i:
            raise OutputError(f"{flag} {out} is the input {inp} itself; choose another output")
        if _within(i, o):
            raise OutputError(f"{flag} {out} contains the input {inp}; choose an output outside it")


def _make_parents(folder: Path, label: str) -> list[Path]:
    """Create ``folder`` and its missing ancestors; returns the folders created (deepest last)."""
    missing = []
    p = folder
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    if p.exists() and not p.is_dir() and not missing:
        raise OutputError(f"{label}: {p} is a file, not a folder")
    created = []
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            if not d.is_dir():
                raise OutputError(f"{label}: {d} is a file, not a folder") from None
            continue
        except NotADirectoryError:
            raise OutputError(f"{label}: {d.parent} is a file, not a folder") from None
        except OSError as exc:
            raise OutputError(f"{label}: cannot create the folder {d}: {exc.strerror or exc}") from None
        created.append(d)
    return created


def _remove_created(created: list[Path]) -> None:
    for d in reversed(created):
        with contextlib.suppress(OSError):
            d.rmdir()  # only if still empty


# ----------------------------------------------------------------------------------------------------------------
# lock and stale temporaries
# ----------------------------------------------------------------------------------------------------------------
def _acquire(path: Path, label: str) -> int:
    """Open and ``flock`` the lock file without blocking; returns the descriptor."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            raise OutputError(f"{label}: cannot write in {path.parent} (creating the lock file {path.name}: "
                              f"{exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 64).decode("ascii", "replace").strip()
            except OSError:
                holder = ""
            os.close(fd)
            who = f" (process {holder})" if holder.isdigit() else ""
            raise OutputError(f"{label} is being written by another videomvs run{who}; wait for it to finish "
                              f"or choose another output (lock file {path})") from None
        except OSError as exc:
            os.close(fd)
            raise OutputError(f"{label}: cannot lock {path}: {exc.strerror or exc}") from None
        # the previous holder may have removed the file between our open and flock: then lock the new one
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode("ascii"))
            return fd
        os.close(fd)


@contextlib.contextmanager
def output_lock(out: str | os.PathLike, *, flag: str = "--out", label: str | None = None) -> Iterator[Path]:
    """Hold an exclusive ``flock`` on ``.NAME.lock`` beside ``out``; yields the lock path.

    The folder that holds ``out`` is created if missing (and removed again, if still empty, when the block fails).
    The lock file holds the process id and is removed when the lock is released.

    Raises:
        OutputError: another run holds the lock, or the folder cannot be created or written.
    """
    label = label or f"{flag} {out}"
    out = absolute(out)
    if out.parent == out:
        raise OutputError(f"{label}: the file-system root cannot be an output")
    created = _make_parents(out.parent, label)
    try:
        path = lock_path(out)
        fd = _acquire(path, label)
        try:
            yield path
        finally:
            with contextlib.suppress(OSError):
                os.unlink(path)  # while still holding it: see _acquire
            os.close(fd)
    except BaseException:
        _remove_created(created)
        raise


def remove_stale_temporaries(out: str | os.PathLike, command: str) -> list[Path]:
    """Remove the temporaries ``.NAME.COMMAND-tmp-*`` beside ``out`` (call it holding :func:`output_lock`).

    Holding the lock of ``out`` means that no live run writes them: they are left over by a killed run.
    Temporaries of other commands and of other outputs are not touched. Returns the paths removed.
    """
    out = absolute(out)
    prefix = temp_prefix(out, command)
    removed = []
    with contextlib.suppress(OSError):
        for p in out.parent.iterdir():
            if p.name.startswith(prefix):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(OSError):
                        p.unlink()
                removed.append(p)
    return removed


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT/SIGTERM arriving inside the block take effect right after it (the renames of a swap are not cut)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous: dict[int, Any] = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler is None:  # installed outside Python: leave it
            continue
        previous[sig] = handler
        signal.signal(sig, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in pending:
            signal.raise_signal(sig)


def _make_temp_folder(out: Path, command: str) -> Path:
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(out, command), dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; the output folder gets the usual permissions
    return tmp


def _wrap_os_error(exc: OSError, label: str) -> OutputError:
    what = exc.strerror or str(exc)
    where = f" ({exc.filename})" if exc.filename else ""
    return OutputError(f"{label}: writing the outputs failed: {what}{where}; nothing was written")


# ----------------------------------------------------------------------------------------------------------------
# output folders
# ----------------------------------------------------------------------------------------------------------------
def _plain_names(values: Iterable[Any]) -> set[str]:
    """Top-level entry names from an untrusted list (no separators, no '.' or '..')."""
    names = set()
    for v in values:
        if isinstance(v, str) and v and v not in (".", "..") and "/" not in v and os.sep not in v:
            names.add(v)
    return names


def _previous_outputs(out: Path, command: str, overwrite: bool, label: str) -> set[str]:
    """The outputs recorded by an earlier run of ``command`` in ``out``; refuses a foreign non-empty folder."""
    if not out.exists():
        return set()
    marker = out / marker_name(command)
    if marker.is_file():
        try:
            return _plain_names(json.loads(marker.read_text(encoding="utf-8")).get("outputs", []))
        except (OSError, ValueError, AttributeError):
            return set()
    try:
        empty = next(out.iterdir(), None) is None
    except OSError as exc:
        raise OutputError(f"{label}: cannot read the folder: {exc.strerror or exc}") from None
    if empty or overwrite:
        return set()
    raise OutputError(
        f"{label} is a non-empty folder that 'videomvs {command}' did not write (no {marker.name} in it); "
        f"choose another folder, or pass --overwrite to write {command}'s outputs into it (replacing files of the "
        "same names; other files are kept)"
    )


def _write_marker(folder: Path, command: str, outputs: Iterable[str], info: Mapping[str, Any] | None) -> None:
    try:
        from importlib.metadata import version

        pkg_version = version("videomvs")
    except Exception:  # noqa: BLE001  (not installed as a distribution)
        pkg_version = None
    record = {"command": command, "videomvs_version": pkg_version,
              "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "outputs": sorted(outputs)}
    if info:
        record.update(info)
    (folder / marker_name(command)).write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")


def _swap_in(tmp: Path, out: Path, owned: set[str], marker: str) -> None:
    """Move the outputs of ``tmp`` into ``out``, replacing the entries named in ``owned``; the marker goes last."""
    if not out.exists():
        try:
            os.rename(tmp, out)
            return
        except OSError as exc:  # created meanwhile by something else: fall back to the entry-wise swap
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY) or not out.is_dir():
                raise
    replaced = tmp / ".videomvs-replaced"
    replaced.mkdir()
    moves: list[tuple[Path, Path]] = []  # (now, before), to undo a swap that fails half-way
    try:
        for name in sorted(owned - {marker, replaced.name}):
            dst, src = out / name, tmp / name
            if dst.exists() or dst.is_symlink():
                os.rename(dst, replaced / name)
                moves.append((replaced / name, dst))
            if src.exists() or src.is_symlink():
                os.rename(src, dst)
                moves.append((dst, src))
        os.replace(tmp / marker, out / marker)
    except BaseException:
        for now, before in reversed(moves):
            with contextlib.suppress(OSError):
                os.rename(now, before)
        raise


@contextlib.contextmanager
def output_folder(out: str | os.PathLike, *, command: str, overwrite: bool = False, outputs: Sequence[str] = (),
                  flag: str = "--out", info: Mapping[str, Any] | None = None) -> Iterator[Path]:
    """Write a command's outputs into a temporary folder beside ``out`` and swap them in when the block succeeds.

    On entry (before the block runs, so before any model or data is loaded by it): refuses an ``out`` that is a
    file or cannot be created or written, takes :func:`output_lock`, removes stale temporaries of ``command``
    beside ``out``, and refuses a non-empty ``out`` without the command's marker unless ``overwrite``.

    On success the top-level entries written into the temporary folder, the names in ``outputs`` and those the
    previous run's marker lists replace their namesakes in ``out`` (an entry of the previous run that this run did
    not write is removed); other entries of ``out`` are kept. The marker ``.videomvs-COMMAND.json`` is written.
    On any error or ``KeyboardInterrupt`` the temporary folder is removed and ``out`` is left as it was; an
    ``OSError`` from the block or the swap becomes an :class:`OutputError`.

    Args:
        out: the output folder.
        command: the command name (marker and temporary names).
        overwrite: allow writing into a non-empty folder without the marker.
        outputs: top-level names the command may write (removed from ``out`` when this run does not write them).
        flag: the option name used in messages.
        info: extra JSON fields for the marker.

    Yields:
        The temporary folder to write into.
    """
    label = f"{flag} {out}"
    out = absolute(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{label} is an existing file; expected a folder (remove it or choose another name)")
    with output_lock(out, label=label):
        remove_stale_temporaries(out, command)
        previous = _previous_outputs(out, command, overwrite, label)
        with _staging(out, command, label) as tmp:  # afterwards: the replaced entries go with it
            yield tmp
            written = {p.name for p in tmp.iterdir()}
            marker = marker_name(command)
            _write_marker(tmp, command, written - {marker}, info)
            with _signals_deferred():
                _swap_in(tmp, out, previous | set(outputs) | written, marker)


@contextlib.contextmanager
def _staging(target: Path, command: str, label: str) -> Iterator[Path]:
    """A temporary folder beside ``target`` for the block, removed afterwards whatever happens; an ``OSError``
    creating it or inside the block becomes an :class:`OutputError` naming ``label``."""
    try:
        tmp = _make_temp_folder(target, command)
    except OSError as exc:
        raise OutputError(f"{label}: cannot write in {target.parent}: {exc.strerror or exc}") from None
    try:
        yield tmp
    except OSError as exc:
        raise _wrap_os_error(exc, label) from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------------------------------------------
# single output files
# ----------------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def output_file(path: str | os.PathLike, *, command: str, overwrite: bool = False,
                is_ours: Callable[[Path], bool] | None = None, flag: str = "--out") -> Iterator[Path]:
    """Like :func:`output_folder` for one file: yields a temporary path (inside a temporary folder beside ``path``)
    that is renamed onto ``path`` when the block succeeds.

    An existing ``path`` is replaced only if ``is_ours(path)`` says the command wrote it, or with ``overwrite``.
    The lock is ``.NAME.lock`` beside the file; stale temporaries ``.NAME.COMMAND-tmp-*`` are removed.
    """
    label = f"{flag} {path}"
    path = absolute(path)
    if path.is_dir():
        raise OutputError(f"{label} is a folder; expected a file name")
    with output_lock(path, label=label):
        remove_stale_temporaries(path, command)
        if (path.exists() or path.is_symlink()) and not overwrite:
            try:
                ours = bool(is_ours(path)) if is_ours is not None else False
            except OSError:
                ours = False
            if not ours:
                raise OutputError(f"{label} exists and was not written by 'videomvs {command}'; choose "
                                  "another name, or pass --overwrite to replace it")
        with _staging(path, command, label) as tmp:
            yield tmp / path.name
            with _signals_deferred():
                os.replace(tmp / path.name, path)


# ----------------------------------------------------------------------------------------------------------------
# streamed .npz
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawArray:
    """A C-order array stored as raw bytes in ``path`` (e.g. appended frame by frame)."""

    path: Path
    dtype: np.dtype
    shape: tuple[int, ...]


_CHUNK = 4 << 20  # bytes copied at a time


def save_npz_streamed(path: str | os.PathLike, arrays: Mapping[str, np.ndarray | RawArray]) -> None:
    """Write ``arrays`` like ``numpy.savez_compressed(path, **arrays)``; :class:`RawArray` members are copied from
    their files in 4 MiB chunks, never loaded whole. The ``.npy`` members are byte-identical to numpy's.
    Not atomic: write into a temporary folder (:func:`output_folder`)."""
    from numpy.lib import format as npy_format

    with zipfile.ZipFile(path, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for key, value in arrays.items():
            with zf.open(key + ".npy", "w", force_zip64=True) as fid:
                if isinstance(value, RawArray):
                    dtype = np.dtype(value.dtype)
                    expected = int(np.prod(value.shape, dtype=np.int64)) * dtype.itemsize
                    size = os.path.getsize(value.path)
                    if size != expected:
                        raise ValueError(f"{value.path}: {size} bytes, expected {expected} for {value.shape} {dtype}")
                    header = {"descr": npy_format.dtype_to_descr(dtype), "fortran_order": False,
                              "shape": tuple(int(s) for s in value.shape)}
                    npy_format.write_array_header_1_0(fid, header)
                    with open(value.path, "rb") as src:
                        while chunk := src.read(_CHUNK):
                            fid.write(chunk)
                else:
                    npy_format.write_array(fid, np.asanyarray(value), allow_pickle=False)
