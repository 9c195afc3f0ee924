"""Keep numba's on-disk cache of the gmix kernels in step with their sources.

Numba checks a cached function against its own source file only: a kernel that calls a kernel
of another module (``likelihood`` calls ``mixture`` and ``prior``; the samplers of
``shapecube.fit.samplers`` call ``likelihood``) keeps its cached machine code after the callee's file changes, so a developer's
edit could be silently ignored. Before the kernels are imported, :func:`drop_if_stale` hashes
the sources of every gmix module and, when the hash differs from the one recorded beside the
cache, deletes the package's cached kernels (numba then compiles them afresh, once). Installed
copies whose folder is read-only (numba then caches in its user directory) are left alone:
their sources do not change.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

_STAMP = "shapecube-gmix-sources.sha256"


def sources_digest(folder: Path) -> str:
    """SHA-256 over the names and contents of the ``*.py`` files of ``folder``."""
    h = hashlib.sha256()
    for path in sorted(folder.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def drop_if_stale(folder: Path, also: tuple[Path, ...] = ()) -> bool:
    """Delete ``folder/__pycache__``'s numba cache files (``*.nbi``, ``*.nbc``) if the sources
    of ``folder`` or of the folders ``also`` (whose kernels it calls) changed since they were
    recorded; True if anything was deleted."""
    cache = folder / "__pycache__"
    digest = "".join(sources_digest(f) for f in (folder, *also))
    stamp = cache / _STAMP
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    dropped = False
    try:
        for f in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
            f.unlink(missing_ok=True)
            dropped = True
        cache.mkdir(exist_ok=True)
        tmp = cache / f".{_STAMP}.tmp"
        tmp.write_text(digest)
        tmp.replace(stamp)
    except OSError:  # read-only install: nothing of ours to keep in step
        pass
    return dropped
