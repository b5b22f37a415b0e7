"""File output that never destroys anything: atomic writes to regular files only.

``atomic_write_text(path, text, inputs=())`` writes to a temporary file in the same folder,
fsyncs it and renames it over ``path``; so a reader sees the old file or the new one, never a
part.  It refuses (:class:`OutputError`, nothing written) when ``path``

* is one of the command's ``inputs`` (same file, also through another name or a link),
* exists and is not a regular file (a symlink, a device such as /dev/null, a folder, a fifo),
* lies below something that is not a folder;

and it reports a full disk, a read-only file system or a missing permission as such.
"""
from __future__ import annotations

import errno
import os
import stat
import tempfile

from .errors import OutputError

_REASONS = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exhausted",
            errno.EROFS: "the file system is read-only", errno.EACCES: "permission denied",
            errno.EPERM: "permission denied", errno.ENOTDIR: "a part of the path is not a folder",
            errno.ENAMETOOLONG: "the file name is too long", errno.EISDIR: "it is a folder"}


def _reason(exc):
    return _REASONS.get(getattr(exc, "errno", None), exc.strerror or str(exc))


def _same_file(a, b):
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_output(path, inputs=(), what="output"):
    """Refuse an output path that would destroy an input or is not a plain file to replace.

    Parameters
    ----------
    path : str or path-like
        The output path.
    inputs : sequence of path-like, optional
        The command's inputs (compared by their real paths).
    what : str, optional
        What the file is, named in error messages.

    Returns
    -------
    str or path-like
        ``path``, unchanged.

    Raises
    ------
    OutputError
        When the path is empty, one of ``inputs``, a symbolic link, a device, a folder, or its
        folder does not exist.
    """
    path = os.fspath(path)
    if not path:
        raise OutputError(f"{what}: empty path")
    for src in inputs:
        if src is not None and (_same_file(path, src)):
            raise OutputError(f"{path}: is an input of this command; refusing to overwrite it "
                              f"(choose another {what} path)")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the {what}: {_reason(exc)}") from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise OutputError(f"{path}: is a symbolic link; refusing to replace it (give the real path)")
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{path}: is a folder; give a file name for the {what}")
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{path}: is not a regular file (a device or a pipe); refusing to replace it")
    folder = os.path.dirname(os.path.abspath(path))
    probe = folder
    while probe and not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if probe and not os.path.isdir(probe):
        raise OutputError(f"{path}: {probe} is not a folder")
    return path


def atomic_write_bytes(path, data, inputs=(), what="output"):
    """Write bytes to ``path`` atomically: a temporary file in the same folder, then a rename.

    Parameters
    ----------
    path : str or path-like
        The output file (checked by :func:`check_output`).
    data : bytes
        The content.
    inputs : sequence of paths
        The command's inputs, never overwritten.
    what : str
        What the file is, named in error messages.

    Raises
    ------
    OutputError
        When the path is refused or the write fails (a full disk is named as such).

    Returns
    -------
    str or path-like
        ``path``.
    """
    path = check_output(path, inputs, what)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path)[:40], dir=folder)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the {what}: {_reason(exc)}") from None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)          # mkstemp makes 0600; give the usual mode
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        check_output(path, inputs, what)        # nothing was swapped in meanwhile
        os.replace(tmp, path)
    except OSError as exc:
        _unlink(tmp)
        raise OutputError(f"{path}: cannot write the {what}: {_reason(exc)}; nothing was written") from None
    except BaseException:
        _unlink(tmp)
        raise
    return path


def atomic_write_text(path, text, inputs=(), what="output"):
    """Write text to ``path`` atomically, as UTF-8 (see :func:`atomic_write_bytes`).

    Parameters
    ----------
    path : str or path-like
        The output file.
    text : str
        The content.
    inputs : sequence of path-like, optional
        The command's inputs, never overwritten.
    what : str, optional
        What the file is, named in error messages.

    Returns
    -------
    str or path-like
        ``path``.

    Raises
    ------
    OutputError
        When the path is refused or the write fails.
    """
    return atomic_write_bytes(path, text.encode("utf-8"), inputs=inputs, what=what)


def _unlink(p):
    try:
        os.unlink(p)
    except OSError:
        pass
