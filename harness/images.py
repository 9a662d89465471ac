"""EXR images with string metadata, written atomically (a killed write never leaves a partial file)."""
from __future__ import annotations

import json
import os
import tempfile

import numpy as np

META_KEY = "guiding_meta"


def write_exr(path: str, image: np.ndarray, meta: dict | None = None) -> None:
    """Write an (H, W, 3) float32 EXR with ``meta`` as JSON in one header attribute, atomically."""
    import OpenEXR
    image = np.ascontiguousarray(np.asarray(image, dtype=np.float32)[..., :3])
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {image.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if meta is not None:
        header[META_KEY] = json.dumps(meta, sort_keys=True)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".exr", dir=folder)
    os.close(fd)
    try:
        with OpenEXR.File(header, {"RGB": image}) as f:
            f.write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
