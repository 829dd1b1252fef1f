"""Files the package writes: checked before the work, locked, written durably.

- :func:`output_file` and :func:`output_folder` check an output path before
  any work (the folder exists and is a folder, not a file; a file can be
  created in it, tried for real rather than guessed from permission bits;
  an existing file only with ``force``), so that a run never fails on its
  output after minutes of work.
- :class:`OutputLock` takes an exclusive lock on a sidecar file ``PATH.lock``
  before an output is created, truncated or replaced, so a second writer
  (``--force`` included) is refused before it touches anything. The kernel
  drops the lock of a process that dies, even by SIGKILL.
- :func:`write_bytes_atomic` writes a whole file to a temporary file in the
  same folder, syncs it to disk and renames it into place: a reader sees the
  old file or the new one, never a part; a failed write (a full disk) leaves
  the old file and no temporary behind.
- :func:`ensure_space` refuses, before any work, an output that cannot fit in
  the free space of its file system or under the process's file-size limit.

Write errors become one :class:`SurrogateHopError` line (:func:`write_error`).
"""
import contextlib
import errno
import os
import re
import tempfile
from pathlib import Path

from .errors import SurrogateHopError

__all__ = ["OutputLock", "output_file", "output_folder", "probe_folder",
           "write_bytes_atomic", "ensure_space", "write_error", "fsync_folder", "reason",
           "errno_of", "FULL_ERRNOS"]

LOCK_SUFFIX = ".lock"
TEMP_PREFIX = ".surrogate-hop-tmp-"   # temporary files beside an output
SPACE_MARGIN = 1.05                   # free space needed, times the estimated size


def _as_path(path, what):
    try:
        return Path(os.fspath(path)).expanduser()
    except TypeError:
        raise SurrogateHopError(f"the {what} path must be a file name, got {path!r}") from None


FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)   # a full disk, quota or size limit
_HDF5_MESSAGE = re.compile(r"error message = '([^']*)'")
_HDF5_ERRNO = re.compile(r"errno = (\d+)")


def errno_of(exc):
    """The OS error number behind an exception, also from libhdf5's message
    (h5py raises OSError, ValueError or RuntimeError with the errno in the text)."""
    if getattr(exc, "errno", None):
        return exc.errno
    m = _HDF5_ERRNO.search(str(exc))
    return int(m.group(1)) if m else None


def reason(exc):
    """The operating system's words for a failed write or read, on one line."""
    if getattr(exc, "strerror", None):
        text = exc.strerror
    else:
        text = str(exc)
        m = _HDF5_MESSAGE.search(text)
        if m:
            text = m.group(1)
        else:
            text = " ".join(text.split())[:200] or type(exc).__name__
    if errno_of(exc) in FULL_ERRNOS:
        text += " (the disk or a quota is full, or a file-size limit is reached)"
    return text


def write_error(path, exc, after=""):
    """A write failure as a one-line SurrogateHopError ('No space left on device' ...)."""
    return SurrogateHopError(f"writing {path} failed: {reason(exc)}"
                             + (f"; {after}" if after else ""))


def _nearest_existing(folder):
    """The folder itself or its nearest existing ancestor, and whether a file
    blocks the way (a path component that is a file, not a folder)."""
    p = folder
    while True:
        if p.exists():
            return p, not p.is_dir()
        if p.parent == p:
            return p, False
        p = p.parent


def probe_folder(folder, what):
    """Create and remove a temporary file in ``folder``: the one sure test
    that files can be written there (permission bits, read-only mounts,
    ACLs and running as root all decide it)."""
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=TEMP_PREFIX + "probe-")
    except OSError as exc:
        raise SurrogateHopError(f"cannot write the {what} in folder {folder} "
                                f"({exc.strerror or exc}); choose another path") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def output_folder(folder, what):
    """Check, before any work, that ``folder`` is or can become a writable folder.

    Nothing is created: an existing folder is probed with a temporary file,
    a missing one through its nearest existing ancestor, which must be a
    folder (not a file).

    Returns
    -------
    Path
    """
    folder = _as_path(folder, what)
    base, blocked = _nearest_existing(folder)
    if blocked:
        raise SurrogateHopError(f"cannot use {folder} for the {what}: {base} is a file, "
                                "not a folder; choose another path")
    probe_folder(base, what)
    return folder


def output_file(path, what, *, force=False, flag="--force"):
    """Check, before any work, that ``path`` can be written as the ``what``.

    The folder must exist and be writable (probed), the path must not be a
    folder, and an existing file is refused unless ``force``.

    Returns
    -------
    Path
    """
    path = _as_path(path, what)
    if path.is_dir():
        raise SurrogateHopError(f"{path} is a folder; give a file name for the {what}, "
                                f"such as {path / 'out.h5'}")
    folder = path.parent
    base, blocked = _nearest_existing(folder)
    if blocked:
        raise SurrogateHopError(f"cannot write the {what} {path}: {base} is a file, "
                                "not a folder; choose another path")
    if base != folder:
        raise SurrogateHopError(f"folder {folder} for the {what} does not exist; create it "
                                "first or choose another path")
    if path.exists() and not force:
        raise SurrogateHopError(f"{path} exists; pass {flag} to overwrite it")
    probe_folder(folder, what)
    return path


def fsync_folder(folder):
    """Sync a folder's entries (a rename into it) to disk, where the OS allows it."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_bytes_atomic(path, data, what="file"):
    """Write ``data`` to ``path`` whole: temporary file, fsync, rename, fsync folder.

    Raises
    ------
    SurrogateHopError
        On any write error; the old file (if any) is left as it was and the
        temporary file is removed.
    """
    path = _as_path(path, what)
    folder = path.parent
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=TEMP_PREFIX, suffix=path.suffix)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise write_error(path, exc, "the old file, if any, is unchanged") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    fsync_folder(folder)
    return path


def ensure_space(path, nbytes, what):
    """Refuse, before any work, an output of about ``nbytes`` that cannot fit:
    the free space of the file system holding ``path``, and the process's
    file-size limit (RLIMIT_FSIZE)."""
    path = _as_path(path, what)
    need = int(nbytes * SPACE_MARGIN)
    try:
        st = os.statvfs(path.parent)
    except (OSError, AttributeError):
        st = None
    if st is not None:
        free = st.f_bavail * st.f_frsize
        if free < need:
            raise SurrogateHopError(
                f"not enough free space for the {what} {path}: it needs about "
                f"{need / 1e6:.1f} MB, {free / 1e6:.1f} MB are free; free some space, "
                "choose another folder or a smaller -n")
    try:
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    except (ImportError, OSError, ValueError):
        soft = None
    if soft is not None and soft != resource.RLIM_INFINITY and soft < need:
        raise SurrogateHopError(
            f"the {what} {path} needs about {need / 1e6:.1f} MB, over this process's "
            f"file-size limit of {soft / 1e6:.1f} MB (ulimit -f); raise the limit or use "
            "a smaller -n")


class OutputLock:
    """Exclusive lock on an output, held on the sidecar file ``PATH.lock``.

    Taken before the output is created, truncated or replaced and held until
    the writer is done; a second writer gets a one-line error at once (no
    waiting). The sidecar is removed on release. After taking the lock the
    sidecar's inode is compared with the path's, so a writer that locked a
    sidecar another writer was just removing tries again instead of holding
    a lock nobody else can see.

    >>> with OutputLock("ds.h5", "dataset"):     # doctest: +SKIP
    ...     write_the_file()
    """

    def __init__(self, path, what="file"):
        self.path = _as_path(path, what)
        self.lock_path = self.path.with_name(self.path.name + LOCK_SUFFIX)
        self.what = what
        self._fd = None

    def acquire(self):
        import fcntl

        for _ in range(100):
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise SurrogateHopError(f"cannot create the lock file {self.lock_path} "
                                        f"({exc.strerror or exc}); choose another path") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise SurrogateHopError(
                    f"{self.path} is in use by another process (it holds {self.lock_path}); "
                    f"wait for that {self.what} writer to finish or stop it; nothing was "
                    "changed") from None
            except OSError as exc:
                if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    return self._hold(fd)   # no locks on this file system: best effort
                os.close(fd)
                raise SurrogateHopError(f"cannot lock {self.lock_path} ({exc.strerror}); "
                                        "choose another path") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return self._hold(fd)
            os.close(fd)    # the sidecar was replaced under us: lock the new one
        raise SurrogateHopError(f"cannot lock {self.lock_path}: it keeps changing")

    def _hold(self, fd):
        self._fd = fd
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        return self

    def release(self):
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.lock_path)    # while still locked: see acquire's inode check
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False
