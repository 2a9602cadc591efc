"""Safe writes: nothing half-written where a reader looks, nothing replaced that bev2pr did not write.

Output folders (``bev2pr synth --out``, ``bev2pr index --out``, …) follow one rule, in
:func:`atomic_output_dir`:

* the folder is built in a hidden sibling ``.<name>.partial-<pid>-<tag>`` and renamed into place when
  complete, so readers see the old folder or the new one, never a mix;
* an existing folder is replaced only with ``overwrite`` and only when it is recognisably an earlier
  output of the *same* command: it holds the marker file :data:`OUTPUT_MARKER`, written last, which
  names the command and every top-level entry it wrote; a folder with anything else in it is refused;
* the current directory and its ancestors are never replaced, nor a symbolic link or a mount point;
* SIGINT and SIGTERM (in the main thread, where SIGTERM still has its default action) remove the
  partial folder; leftovers of a run killed outright (SIGKILL, power loss) are recognised by their
  name, their marker and their dead process, and removed (or, for a replaced folder caught mid-swap,
  restored) by the next run for the same output;
* folders and files get the permissions the umask gives (no 0700 from ``mkdtemp``).
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import signal
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from bev2pr.errors import Bev2prError
from bev2pr.utils.warn import warn

#: Written last into every output folder: ``{"command", "entries", "bev2pr"}`` and the command's own keys.
OUTPUT_MARKER = ".bev2pr-output.json"
#: Written first into a partial folder: ``{"command", "pid", "host"}``; lets a later run recognise it.
PARTIAL_MARKER = ".bev2pr-partial.json"


class OutputExistsError(Bev2prError, FileExistsError):
    """An output path that bev2pr refuses to write or replace; the message says what it found."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def read_output_marker(folder: str | os.PathLike) -> dict | None:
    """The :data:`OUTPUT_MARKER` of ``folder`` (``None`` if it has none or it is not a JSON object)."""
    return _read_json(Path(folder) / OUTPUT_MARKER)


def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _listing(path: Path, names: list[str], limit: int = 4) -> str:
    shown = [f"{n}/" if (path / n).is_dir() else n for n in sorted(names)[:limit]]
    return ", ".join(shown) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def check_output_dir(out: str | os.PathLike, command: str, overwrite: bool = False, flag: str = "--out") -> Path:
    """Raise :class:`OutputExistsError` unless ``out`` may be written as the output of ``command``.

    Allowed: a path that does not exist, an empty folder, or — with ``overwrite`` — a folder whose
    :data:`OUTPUT_MARKER` says ``command`` wrote it and that holds nothing else than what it wrote.
    Returns the absolute path.
    """
    given = Path(out)
    path = given.absolute()
    what = f"{flag} {given}"
    if path.is_symlink():
        raise OutputExistsError(f"{what} is a symbolic link (to {os.readlink(path)}); give the folder itself, "
                                f"bev2pr replaces a folder by renaming and would replace the link")
    here = Path.cwd().resolve()
    target = path.resolve()
    if target == here or target in here.parents:
        raise OutputExistsError(f"{what} is the current directory or one of its parents; bev2pr never replaces "
                                f"it: give a new folder, e.g. {flag} {given / 'out'}")
    if not path.exists():
        check_writable_parent(path, what)
        return path
    if not path.is_dir():
        raise OutputExistsError(f"{what} exists and is a file, not a folder; give a new or empty folder")
    check_writable_parent(path, what)
    if os.path.ismount(path):
        raise OutputExistsError(f"{what} is a mount point, which cannot be replaced by a rename; give a folder "
                                f"inside it, e.g. {flag} {given / 'out'}")
    names = [p.name for p in path.iterdir()]
    if not names:
        return path
    marker = _read_json(path / OUTPUT_MARKER)
    if marker is None:
        raise OutputExistsError(f"{what} exists and is not an output of `bev2pr {command}` (no {OUTPUT_MARKER}; it "
                                f"holds {_listing(path, names)}); bev2pr only replaces folders it wrote: give a "
                                f"new or empty folder")
    if marker.get("command") != command:
        raise OutputExistsError(f"{what} is an output of `bev2pr {marker.get('command')}`, not of `bev2pr "
                                f"{command}`; give another folder")
    foreign = sorted(set(names) - set(marker.get("entries", [])) - {OUTPUT_MARKER})
    if foreign:
        raise OutputExistsError(f"{what} is an output of `bev2pr {command}` but also holds {_listing(path, foreign)}, "
                                f"which bev2pr did not write; move them away or give another folder")
    if not overwrite:
        raise OutputExistsError(f"{what} already holds an output of `bev2pr {command}`; pass --overwrite to "
                                f"replace it")
    return path


def check_writable_parent(path: Path, what: str) -> None:
    """Raise ``OSError`` (naming ``what``) unless the nearest existing ancestor of ``path`` is a folder
    where new entries can be made; a file on the way is an :class:`OutputExistsError`."""
    parent = Path(path).absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputExistsError(f"{what}: {parent} is a file, so no folder can be made below it")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, f"cannot write {what}: its folder {parent} does not let bev2pr create "
                                            f"entries (Permission denied)")


def _partial_re(name: str, kind: str) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(name)}\.{kind}-(\d+)-[0-9a-f]+$")


def clean_leftovers(out: Path) -> list[Path]:
    """Remove the partial folders of dead runs for ``out``; restore an ``out`` lost mid-swap.

    Only folders named like ours, holding our marker, written on this host by a process that no longer
    runs, are touched. Returns the paths removed (with a warning for each).
    """
    out = Path(out).absolute()
    parent, host = out.parent, socket.gethostname()
    removed: list[Path] = []
    if not parent.is_dir():
        return removed
    for kind in ("old", "partial"):
        pattern = _partial_re(out.name, kind)
        for p in sorted(parent.iterdir()):
            m = pattern.match(p.name)
            if not m or not p.is_dir() or p.is_symlink():
                continue
            info = _read_json(p / PARTIAL_MARKER)
            if info is None or info.get("host") != host or _pid_alive(int(m.group(1))):
                continue
            if kind == "old" and not out.exists() and (p / "old" / OUTPUT_MARKER).is_file():
                os.replace(p / "old", out)  # killed between the two renames of a swap: put the old one back
                warn(f"restored {out} from {p}, left by an interrupted run (process {m.group(1)})", RuntimeWarning)
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            warn(f"removed {p}, left by an interrupted run (process {m.group(1)})", RuntimeWarning)
    return removed


def _new_sibling(out: Path, kind: str, command: str) -> Path:
    """``.<name>.<kind>-<pid>-<tag>`` beside ``out``, made with the umask's permissions."""
    path = out.parent / f".{out.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        os.mkdir(path)  # mode 0o777 & ~umask, unlike mkdtemp's 0o700
    except OSError as err:
        raise type(err)(err.errno, f"cannot write {out}: its folder {out.parent} does not let bev2pr create "
                                   f"entries ({err.strerror})") from None
    (path / PARTIAL_MARKER).write_text(json.dumps({"command": command, "pid": os.getpid(),
                                                   "host": socket.gethostname()}))
    return path


class Terminated(SystemExit):
    """Raised in the main thread by SIGTERM or SIGHUP inside :func:`terminate_as_exit`; exit code 128 + signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signal_name = signal.Signals(signum).name


def _raise_terminated(signum, frame):  # noqa: ARG001 - signal handler signature
    raise Terminated(signum)


@contextmanager
def terminate_as_exit() -> Iterator[None]:
    """While inside, SIGTERM and SIGHUP raise :class:`Terminated` (exit code 128 + signal) so that cleanup runs.

    Main thread only, and only for signals that still have their default action: a handler of the
    caller's is left alone.
    """
    taken = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            if signal.getsignal(sig) is signal.SIG_DFL:
                signal.signal(sig, _raise_terminated)
                taken.append(sig)
    try:
        yield
    finally:
        for sig in taken:
            signal.signal(sig, signal.SIG_DFL)


@contextmanager
def _signals_blocked() -> Iterator[None]:
    """Defer SIGINT/SIGTERM over a few renames, so that they happen all or not at all."""
    sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextmanager
def atomic_output_dir(out: str | os.PathLike, command: str, overwrite: bool = False,
                      flag: str = "--out", meta: dict | None = None) -> Iterator[Path]:
    """Yield a partial folder to fill; on success it replaces ``out`` in one rename (see the module doc).

    ``meta``: more keys for the folder's :data:`OUTPUT_MARKER` (e.g. ``{"format": 2}``, the output's format).
    On any exception, SIGINT and SIGTERM included, the partial folder is removed and ``out`` is untouched.
    Raises :class:`OutputExistsError` before any work when ``out`` may not be written.
    """
    out = check_output_dir(out, command, overwrite, flag)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise type(err)(err.errno, f"cannot write {flag} {out}: cannot create its folder {out.parent} "
                                   f"({err.strerror})") from None
    clean_leftovers(out)
    with terminate_as_exit():
        tmp = _new_sibling(out, "partial", command)
        try:
            yield tmp
            (tmp / PARTIAL_MARKER).unlink()
            entries = sorted(p.name for p in tmp.iterdir())
            # No time stamp: outputs of the same inputs stay byte-identical.
            write_text_atomic(tmp / OUTPUT_MARKER, json.dumps({"command": command, "entries": entries,
                                                               "bev2pr": _version(), **(meta or {})},
                                                              indent=1) + "\n")
            check_output_dir(out, command, overwrite, flag)  # nothing appeared there meanwhile
            trash = _new_sibling(out, "old", command) if out.exists() else None
            with _signals_blocked():
                if trash is not None:
                    os.replace(out, trash / "old")
                os.replace(tmp, out)
            if trash is not None:
                shutil.rmtree(trash, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


@contextmanager
def exclusive_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive ``flock`` on the file ``path`` (created if needed); a second process entering waits
    until the first leaves. The file is removed while still held, so nothing is left behind: a process that
    then makes a new one comes after the guarded work is done (a waiter on the old one is let in as well)."""
    import fcntl

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)  # closing releases the lock


def _version() -> str:
    from bev2pr import __version__

    return __version__


@contextmanager
def _temporary_sibling(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path``, removed if the block fails (interruptions included)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(3)}.part")
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary sibling of ``path`` and rename it into place; an ``OSError`` names ``path``,
    not the temporary file."""
    write_bytes_atomic(path, text.encode("utf-8"), strict=True)


_UNWRITABLE: set[Path] = set()  # cache folders already warned about


def write_bytes_atomic(path: Path, data: bytes, strict: bool = False) -> bool:
    """Write ``data`` to a temporary sibling of ``path`` and rename it into place.

    With ``strict`` an ``OSError`` propagates. Otherwise (caches) it returns False and warns once per
    folder (full disk, read-only cache): callers that only cache go on without the cache.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with _temporary_sibling(path) as tmp:
            tmp.write_bytes(data)
            os.replace(tmp, path)
    except OSError as err:
        if strict:  # name the file asked for, not its temporary sibling
            raise type(err)(err.errno, f"cannot write {path}: {err.strerror or err}") from None
        if path.parent not in _UNWRITABLE:
            _UNWRITABLE.add(path.parent)
            warn(f"could not write the cache file {path}: {err.strerror or err}; continuing without "
                          f"caching in {path.parent}", RuntimeWarning)
        return False
    return True


def write_image_atomic(path: Path, image: np.ndarray, params: list[int] | None = None, strict: bool = False) -> bool:
    """Encode ``image`` (BGR or gray uint8) by the suffix of ``path`` and write it as :func:`write_bytes_atomic`."""
    path = Path(path)
    import cv2  # here: the CLI's parser imports this module and must start fast

    try:  # an unknown suffix raises cv2.error (it does not return False)
        ok, buf = cv2.imencode(path.suffix, image, params or [])
    except cv2.error:
        ok = False
    if not ok:
        raise Bev2prError(f"cannot write {path}: cv2 cannot encode an image of shape {image.shape} as "
                          f"{path.suffix or 'a file without a suffix'}; give a .png (or .jpg)")
    return write_bytes_atomic(path, buf.tobytes(), strict)


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 4 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()
