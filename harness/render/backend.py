"""Mitsuba/Dr.Jit start-up: find a usable libLLVM, choose the variant, import Mitsuba once.

Every entry point calls :func:`init` before touching Mitsuba, because

* Dr.Jit's LLVM backend needs libLLVM >= 17 (LLVM 14/15 cannot select ``llvm.minimum`` and crash
  with "Cannot select fminimum"), located through ``DRJIT_LIBLLVM_PATH`` which must be set before
  ``import mitsuba``;
* ``mi.SamplingIntegrator`` and friends only exist after ``mi.set_variant``, so modules that subclass
  Mitsuba types are imported after this.

Variant choice, first match wins: the ``variant`` argument (from a config), the environment variable
``GUIDING_VARIANT``, ``cuda_ad_rgb`` when a CUDA device answers, else ``llvm_ad_rgb``.
"""
from __future__ import annotations

import ctypes
import glob
import os
import re
import sys

if __name__ == "__main__":  # run as a script by `make setup`, before the project is installed
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from harness.errors import UserError  # noqa: E402

SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")
MIN_LLVM = 17
ENV_VARIANT = "GUIDING_VARIANT"
INSTALL_HINT = ("install libLLVM >= 17 (Debian/Ubuntu: 'apt-get install libllvm19') or set "
                "DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= 17")


_state: dict = {}


def _llvm_version(path: str) -> int | None:
    """Major version of a libLLVM file, read from its name (libLLVM-19.so, libLLVM.so.19.1, ...)."""
    name = os.path.basename(os.path.realpath(path))
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", name)
    return int(m.group(1)) if m else None


def find_libllvm() -> str | None:
    """Newest libLLVM >= 17 on the usual library paths, or None."""
    patterns = ["/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
                "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/lib64/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*",
                "/opt/homebrew/opt/llvm/lib/libLLVM.dylib", "/usr/local/opt/llvm/lib/libLLVM.dylib"]
    found = []
    for pattern in patterns:
        for path in glob.glob(pattern):
            version = _llvm_version(path)
            if version is not None and version >= MIN_LLVM and os.path.isfile(path):
                found.append((version, os.path.realpath(path)))
    return max(found)[1] if found else None


def ensure_libllvm() -> str:
    """Set DRJIT_LIBLLVM_PATH to a usable libLLVM (unless set already) and return it."""
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path:
        if not os.path.isfile(path):
            raise UserError(f"DRJIT_LIBLLVM_PATH={path} does not exist; {INSTALL_HINT}")
        version = _llvm_version(path)
        if version is not None and version < MIN_LLVM:
            raise UserError(f"DRJIT_LIBLLVM_PATH={path} is LLVM {version}, which crashes Dr.Jit; {INSTALL_HINT}")
        return path
    path = find_libllvm()
    if path is None:
        raise UserError(f"no libLLVM >= {MIN_LLVM} found; {INSTALL_HINT}")
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


def physical_memory() -> int:
    """Bytes of RAM on this machine (0 if unknown)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def check_memory(n_paths: int, bytes_per_path: int, width: int, height: int, what: str) -> None:
    """Refuse, before any work, a pass whose path state and film cannot fit in memory."""
    need = n_paths * bytes_per_path + width * height * 5 * 4 * 3  # film, block and developed image
    have = physical_memory()
    if have and need > 0.8 * have:
        raise UserError(f"{what}: {width}x{height} with {n_paths // max(width * height, 1)} spp per pass needs about "
                        f"{need / 2**30:.1f} GiB, more than 80% of this machine's {have / 2**30:.1f} GiB; "
                        "lower the resolution or the spp per pass")


def cuda_available() -> bool:
    """True when the CUDA driver loads and reports at least one device (no Mitsuba import needed)."""
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return False
    count = ctypes.c_int(0)
    try:
        return cuda.cuInit(0) == 0 and cuda.cuDeviceGetCount(ctypes.byref(count)) == 0 and count.value > 0
    except AttributeError:
        return False


def choose_variant(variant: str | None = None) -> str:
    """The variant to use (see module docstring); raises UserError for an unknown name."""
    source = "config" if variant else ENV_VARIANT
    variant = variant or os.environ.get(ENV_VARIANT) or ("cuda_ad_rgb" if cuda_available() else "llvm_ad_rgb")
    if variant not in SUPPORTED_VARIANTS:
        raise UserError(f"unknown variant '{variant}' (from {source}); "
                        f"supported: {', '.join(SUPPORTED_VARIANTS)}")
    return variant


def init(variant: str | None = None):
    """Import Mitsuba with the chosen variant set; returns the ``mitsuba`` module.

    Calling it again with the same (or no) variant is free; asking for a different variant after
    Mitsuba types were subclassed is refused, because those classes would belong to the old variant.
    """
    if "variant" in _state:
        if variant is not None and variant != _state["variant"]:
            raise UserError(f"variant already set to {_state['variant']}; cannot switch to {variant} "
                            "in the same process")
        return _state["mi"]
    chosen = choose_variant(variant)
    if chosen.startswith("llvm"):
        ensure_libllvm()
    import mitsuba as mi
    try:
        mi.set_variant(chosen)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"variant {chosen} cannot be used here: {exc}") from None
    _state.update(variant=chosen, mi=mi)
    return mi


def variant() -> str:
    """The variant chosen by :func:`init` (initialising with defaults if needed)."""
    init()
    return _state["variant"]


def setup_libllvm() -> int:
    """``make setup`` step, stdlib only: install Debian's libllvm19 when no libLLVM >= 17 exists.

    Installs only where it can (root and apt-get); elsewhere it prints what to install and returns 0,
    because a machine may use the CUDA variant alone. Returns non-zero only if an install failed.
    """
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if (path and os.path.isfile(path)) or find_libllvm():
        return 0
    return _apt_install("libllvm19", "Dr.Jit's LLVM backend needs libLLVM >= 17", f"libLLVM >= {MIN_LLVM}",
                        INSTALL_HINT)


def _apt_install(package: str, why: str, what: str, hint: str) -> int:
    """Install a Debian package where this process can (root and apt-get, with one ``apt-get update``
    retry); elsewhere print one warning line. Returns non-zero only if an install failed."""
    import shutil
    import subprocess
    import sys
    if hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get"):
        print(f"installing {package} ({why})", flush=True)
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.STDOUT,
                 "env": dict(os.environ, DEBIAN_FRONTEND="noninteractive")}  # never a debconf prompt in CI
        if subprocess.run(["apt-get", "install", "-y", "-q", package], **quiet).returncode != 0:
            subprocess.run(["apt-get", "update", "-q"], **quiet)
            if subprocess.run(["apt-get", "install", "-y", "-q", package], **quiet).returncode != 0:
                print(f"error: apt-get could not install {package}; {hint}", file=sys.stderr)
                return 1
        return 0
    print(f"warning: no {what} here and no root/apt-get to install it; {hint}", file=sys.stderr)
    return 0


def find_chromium() -> str | None:
    """The browser the report's page test drives: $GUIDING_CHROMIUM, else chromium on the PATH."""
    import shutil
    given = os.environ.get("GUIDING_CHROMIUM")
    if given:
        return given if os.path.isfile(given) else None
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


CHROMIUM_HINT = ("install Debian's chromium ('apt-get install chromium', as root) or set GUIDING_CHROMIUM to a "
                 "Chromium binary; the report page's browser test needs it")


def setup_chromium() -> int:
    """``make setup`` step, stdlib only: install Debian's chromium (for the report page's browser test)
    where it can (root and apt-get); elsewhere one warning line. Non-zero only if an install failed."""
    if find_chromium():
        return 0
    return _apt_install("chromium", "the report page is tested in a real browser", "chromium", CHROMIUM_HINT)


if __name__ == "__main__":
    raise SystemExit(setup_libllvm() or setup_chromium())
