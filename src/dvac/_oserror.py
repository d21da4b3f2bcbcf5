"""OSErrors that name their file, so that a failed write reads as one line saying which file and why.

Python names the file of an OSError only when a call that takes the path fails (``open``, ``mkdir``,
``os.replace``); a failed ``write``, ``flush`` or ``fsync`` (a full disk, a file-size limit) raises one with
``filename=None``, and so do libraries that write through their own file handles (pyarrow raises
``OSError(errno, message)``). The command line prints an OSError as its file and its reason; without the
file, a user cannot tell which of a command's outputs failed. Internal; standard library only.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["naming_the_file"]


@contextlib.contextmanager
def naming_the_file(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise an OSError that carries an errno but no filename as the same error naming ``path``.

    An OSError without an errno is dvac's own message (a missing input, worded by dvac) and one that
    names its file already says where; both pass unchanged. The new error keeps the errno (and so its
    subclass, e.g. FileNotFoundError for ENOENT) and chains the original.
    """
    try:
        yield
    except OSError as err:
        if err.errno is None or err.filename is not None:
            raise
        raise OSError(err.errno, err.strerror or str(err), os.fspath(path)) from err
