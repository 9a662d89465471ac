"""The C kernels of ``grid_kernels.c`` (row-sparse grid gradients and Adam over touched rows), compiled
on first use with the system C compiler and called through ctypes on PyTorch's CPU buffers.

Why: as sequences of PyTorch gathers, scatters and scans, the two grids' sparse gradients and Adam over
their rows took close to half of a DF train step (docs/measurements.md, "constants measured"); the C
loops do each in one pass. The PyTorch code in :mod:`methods.blocks.training` stays the reference (tests
compare the two) and the fallback: without a compiler, on a GPU tensor, or with
``PATHGUIDE_NATIVE=0`` in the environment, nothing here is used.

The shared library is cached under ``$XDG_CACHE_HOME/pathguide`` (default ``~/.cache/pathguide``), named by
a hash of the source, the compiler's version and flags and the CPU's flags (it is built with
``-march=native``), so a changed source or another machine builds its own.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SOURCE = Path(__file__).with_name("grid_kernels.c")
FLAGS = ["-O3", "-march=native", "-fno-fast-math", "-ffp-contract=off", "-fPIC", "-shared"]
_LIB = None          # ctypes library, False once loading failed
_WHY = None          # why it is not available (shown by ``status``)


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _build() -> Path:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler (cc/gcc) on PATH")
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    key = hashlib.sha256("\0".join([SOURCE.read_text(), version, " ".join(FLAGS), _cpu_flags()]).encode())
    name = f"grid_kernels-{key.hexdigest()[:16]}.so"
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "pathguide"
    try:
        cache.mkdir(parents=True, exist_ok=True)
        if not os.access(cache, os.W_OK) and not (cache / name).exists():
            raise OSError("not writable")
    except OSError:              # a read-only home: build in the temporary directory instead
        cache = Path(tempfile.gettempdir()) / f"pathguide-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
        cache.mkdir(parents=True, exist_ok=True)
    lib = cache / name
    if lib.exists():
        return lib
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
    os.close(fd)
    try:
        out = subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp, "-lm"], capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"{cc} failed: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
        os.replace(tmp, lib)         # atomic: a concurrent build leaves one complete file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def library():
    """The loaded kernels, or None (with the reason in :func:`status`)."""
    global _LIB, _WHY
    if _LIB is None:
        if os.environ.get("PATHGUIDE_NATIVE", "1") == "0":
            _LIB, _WHY = False, "disabled by PATHGUIDE_NATIVE=0"
        else:
            try:
                lib = ctypes.CDLL(str(_build()))
                p, i64, f32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float
                lib.grid_row_gradients.restype = i64
                lib.grid_row_gradients.argtypes = [p, p, i64, i64, p, i64, p, p, i64, p, p]
                lib.adam_rows.restype = i64
                lib.adam_rows.argtypes = [p, p, p, p, i64, p, p, i64, i64, p, i64, f32, f32, f32, f32]
                lib.gather_rows.restype = None
                lib.gather_rows.argtypes = [p, p, i64, i64, p]
                _LIB = lib
            except Exception as exc:  # noqa: BLE001 -- any failure means: use the PyTorch path
                _LIB, _WHY = False, f"{type(exc).__name__}: {exc}"
                print(f"warning: native grid kernels unavailable ({_WHY}); using the PyTorch path", file=sys.stderr)
    return _LIB or None


def status() -> str:
    """'on' or 'off (reason)', for provenance."""
    return "on" if library() is not None else f"off ({_WHY})"


def usable(*tensors) -> bool:
    """The kernels can take these tensors: the library loaded and every tensor is on the CPU."""
    return all(t.device.type == "cpu" for t in tensors) and library() is not None


def _ptr(t):
    return ctypes.c_void_p(t.data_ptr())


def row_gradients(index, weight, grad, corners: int, n_rows: int, scratch, mark):
    """Sums of weight x grad per touched table row: ``index`` (K,) int32 table rows, ``weight`` (K,)
    float32, ``grad`` (K / corners, C) float32, one row per group of ``corners`` consecutive entries.
    ``scratch`` (n_rows, C) float32 and ``mark`` (n_rows,) uint8 must be zero and are left zero.
    Returns (rows (n,) int64 ascending, values (n, C) float32)."""
    import torch
    index, weight, grad = index.contiguous(), weight.contiguous(), grad.contiguous()
    k, cols = index.numel(), grad.shape[1]
    assert index.dtype == torch.int32 and weight.dtype == grad.dtype == scratch.dtype == torch.float32
    assert grad.shape[0] * corners == k and scratch.shape == (n_rows, cols) and mark.numel() == n_rows
    cap = min(k, n_rows)
    rows = torch.empty(cap, dtype=torch.int64)
    values = torch.empty(cap, cols, dtype=torch.float32)
    n = library().grid_row_gradients(_ptr(index), _ptr(weight), k, corners, _ptr(grad), cols, _ptr(scratch),
                                     _ptr(mark), n_rows, _ptr(rows), _ptr(values))
    if n < 0:
        scratch.zero_()
        mark.zero_()
        raise IndexError(f"grid_row_gradients: corner {-1 - n} names row {int(index[-1 - n])}, outside the "
                         f"table's {n_rows} rows")
    return rows[:n], values[:n]


def adam_rows(p, m, v, steps, rows, grad, lr_table, b1: float, b2: float, eps: float, l2: float) -> None:
    """In place on ``rows`` of the 2-D float32 tables p, m, v and the int32 step counters (see
    ``adam_rows`` in grid_kernels.c); ``grad`` (len(rows), C) in the order of ``rows``."""
    import torch
    assert p.is_contiguous() and m.is_contiguous() and v.is_contiguous() and steps.is_contiguous()
    assert p.dtype == m.dtype == v.dtype == lr_table.dtype == torch.float32 and steps.dtype == torch.int32
    if rows.numel() == 0:
        return
    rows, grad = rows.to(torch.int64).contiguous(), grad.reshape(rows.numel(), -1).contiguous()
    assert m.shape == v.shape == p.shape and steps.numel() == p.shape[0] and lr_table.is_contiguous()
    err = library().adam_rows(_ptr(p), _ptr(m), _ptr(v), _ptr(steps), p.shape[0], _ptr(rows), _ptr(grad),
                              rows.numel(), grad.shape[1], _ptr(lr_table), lr_table.numel(), b1, b2, eps, l2)
    if err < 0:
        raise IndexError(f"adam_rows: row {int(rows[-1 - err])} is outside the table's {p.shape[0]} rows "
                         f"or past the learning-rate table ({lr_table.numel()} steps)")


def gather_rows(table, index, out, threads: int = 1) -> None:
    """out[i] = table[index[i]]: ``table`` (R, W) float32, ``index`` (N,) int64 inside the table, ``out``
    (N, W) float32, all contiguous CPU tensors; ``threads`` calls on equal slices at once (ctypes
    releases the GIL for each)."""
    assert table.is_contiguous() and index.is_contiguous() and out.is_contiguous()
    width, n = table.shape[1], index.numel()
    lib = library()
    bounds = [n * k // threads for k in range(threads + 1)]

    def part(k):
        lo, hi = bounds[k], bounds[k + 1]
        lib.gather_rows(_ptr(table), ctypes.c_void_p(index.data_ptr() + 8 * lo), hi - lo, width,
                        ctypes.c_void_p(out.data_ptr() + 4 * width * lo))
    if threads == 1:
        part(0)
        return
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(part, range(threads)))
