"""A folder's files with their times and bytes: what a command that must write nothing (a dry run)
is checked against."""
from __future__ import annotations

import hashlib
import os


def tree(folder) -> dict:
    """``folder`` and everything under it: path -> (mtime_ns, size, sha256 of a file's bytes); {} if absent."""
    if not os.path.exists(folder):
        return {}
    st = os.stat(folder)
    out = {".": (st.st_mtime_ns, st.st_size, None)}   # a file made and removed again shows in its folder's mtime
    for where, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = os.path.join(where, name)
            st = os.stat(path)
            digest = None
            if name in files:
                with open(path, "rb") as fh:
                    digest = hashlib.sha256(fh.read()).hexdigest()
            out[os.path.relpath(path, folder)] = (st.st_mtime_ns, st.st_size, digest)
    return out
