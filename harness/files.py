"""EXR images with string metadata, written atomically (a killed write never leaves a partial file)."""
from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile

import numpy as np

META_KEY = "guiding_meta"
TMP_PREFIX = ".tmp-"  # atomic writes go to a file named so, then are renamed; a resumed sweep removes leftovers


@contextlib.contextmanager
def atomic_file(path: str):
    """Yield a temporary path beside ``path`` to write; rename it into place on success, delete it on
    any failure (a full disk, an interrupt), so a reader never sees half a file."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    try:
        # no extension of its own: a glob for *.json or *.exr (a user's script, a resumed sweep) never sees it
        fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, dir=folder)
    except OSError as exc:  # name the file meant, not the temporary one
        raise OSError(exc.errno, exc.strerror, path) from None
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.filename in (None, tmp):
            raise OSError(exc.errno, exc.strerror, path) from exc
        raise


def write_exr(path: str, image: np.ndarray, meta: dict | None = None) -> None:
    """Write an (H, W, 3) float32 EXR with ``meta`` as JSON in one header attribute, atomically."""
    import OpenEXR
    image = np.ascontiguousarray(np.asarray(image, dtype=np.float32)[..., :3])
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {image.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if meta is not None:
        header[META_KEY] = json.dumps(meta, sort_keys=True)
    with atomic_file(path) as tmp, OpenEXR.File(header, {"RGB": image}) as f:
        try:
            f.write(tmp)
        except RuntimeError as exc:  # OpenEXR reports a failed write as RuntimeError with the OS's text
            code = errno.ENOSPC if "No space left" in str(exc) else errno.EIO
            raise OSError(code, os.strerror(code), path) from exc


def read_exr(path: str) -> tuple[np.ndarray, dict]:
    """(H, W, 3) float32 pixels (alpha dropped) and the metadata dict ({} when absent)."""
    import OpenEXR
    with OpenEXR.File(path) as f:
        meta = f.header().get(META_KEY)  # read before the file closes: the header dict is cleared then
        channels = f.channels()
        if "RGB" in channels:
            pixels = np.array(channels["RGB"].pixels, dtype=np.float32)
        elif "RGBA" in channels:
            pixels = np.array(channels["RGBA"].pixels, dtype=np.float32)
        else:
            pixels = np.stack([np.array(channels[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)
    return pixels[..., :3], (json.loads(meta) if isinstance(meta, str) else {})


def read_exr_meta(path: str) -> dict:
    """The metadata dict of an EXR written by :func:`write_exr`, from its header alone (no pixels read)."""
    import OpenEXR
    with OpenEXR.File(path, header_only=True) as f:
        meta = f.header().get(META_KEY)
    return json.loads(meta) if isinstance(meta, str) else {}


# what a full disk, a read-only or revoked folder and a failing device raise on write
WRITE_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EFBIG, errno.EIO}


class WriteError(OSError):
    """A results file could not be written (disk full, read-only folder): the CLI prints one line."""


def write_atomic(path: str, text: str) -> None:
    with atomic_file(path) as tmp, open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
