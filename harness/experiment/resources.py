"""Process resources a cell accounts for outside its clock: peak memory, freed memory handed back,
and the kernels Dr.Jit compiled during the passes (which the warm-up exists to keep out)."""
from __future__ import annotations

import os


def reset_peak_rss() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def peak_rss_mb() -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def release_memory() -> None:
    """Hand freed memory back to the system: Python's cycles, Dr.Jit's allocation cache, glibc's free
    lists. Harness housekeeping, so a cell runs it outside its budget clock (``gc.collect`` alone can
    take a tenth of a second in a large process)."""
    import gc

    import drjit as dr
    gc.collect()
    dr.flush_malloc_cache()
    _malloc_trim()


def _malloc_trim() -> None:
    import ctypes
    import ctypes.util
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "malloc_trim"):
            libc.malloc_trim(0)
    except OSError:       # not glibc: nothing to trim
        pass


def kernel_cache_dir() -> str | None:
    """Dr.Jit's on-disk kernel cache (``DRJIT_CACHE_DIR``, else ``~/.drjit``), None if it has none."""
    path = os.environ.get("DRJIT_CACHE_DIR") or (os.path.join(os.environ["HOME"], ".drjit")
                                                  if os.environ.get("HOME") else None)
    return path if path and os.path.isdir(path) else None


def kernel_cache_files() -> set | None:
    """Names of the kernels in Dr.Jit's disk cache (None without one). Dr.Jit writes a kernel there
    when it compiles one, and only then (in-memory hits and loads from disk write nothing), so what
    is new between two calls is what was compiled in between. Listing takes milliseconds and runs
    outside the clock: no Dr.Jit instrumentation inside the timed passes."""
    path = kernel_cache_dir()
    if path is None:
        return None
    try:
        return set(os.listdir(path))
    except OSError:
        return None


def kernels_compiled_since(before: set | None) -> int | None:
    """How many kernels were compiled since ``before`` (:func:`kernel_cache_files`); None if unknown.
    A kernel compiled during a cell's passes is time the method did not spend guiding (two of them
    can make a short pass twenty times longer), which the warm-up exists to keep out; the runs table keeps the count so a table can say where it failed. The window is
    the cell's first pass to its last, so the snapshots between passes (outside the clock, NumPy)
    are in it too. (Another process sharing the cache at the same time would add its kernels: one
    sweep per cache directory.)"""
    after = kernel_cache_files()
    if before is None or after is None:
        return None
    return len(after - before)
