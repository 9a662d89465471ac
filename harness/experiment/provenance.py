"""Provenance: what every stored number carries (commit, versions, variant, device, native kernels)."""
from __future__ import annotations

import os

from harness.render import backend


def provenance() -> dict:
    """Versions and device to store beside every number."""
    import platform
    mi = backend.init()
    import drjit as dr
    info = {"variant": backend.variant(), "mitsuba": mi.__version__, "drjit": dr.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "cpu_count": os.cpu_count(), "device": cpu_device()}
    if backend.variant().startswith("llvm"):
        info["libllvm"] = os.environ.get("DRJIT_LIBLLVM_PATH")
    else:
        info["device"] = f"cuda: {gpu_model()}"
    from methods.blocks import native
    info["grid_kernels"] = native.status()   # the C training kernels of grid methods, or why they are off
    info["git"] = git_revision()
    return info


def cpu_device() -> str:
    """The CPU as a cell's ``device`` names it: model, core count and :func:`isa_level`. Two VMs can
    report one model name and differ in their vector instructions (an AMD EPYC with AVX2 only, another
    with AVX-512): their equal-time costs differ, so a table that joins cells must be able to tell them
    apart from the cells alone."""
    level = isa_level()
    return f"cpu: {cpu_model()} x{os.cpu_count()}" + (f" ({level})" if level else "")


def isa_level(flags=None) -> str:
    """The widest vector instruction set among ``flags`` (default: this CPU's :func:`cpu_flags`), short:
    'avx512+amx', 'avx512+bf16', 'avx512', 'avx2', 'avx', 'sse4_2', or '' where none is read. It sets
    Dr.Jit's LLVM vector width and PyTorch's GEMM paths (AMX and AVX512-BF16 make bf16 products fast)."""
    have = set(cpu_flags() if flags is None else flags)
    if "avx512f" in have:
        extra = "amx" if "amx_tile" in have else "bf16" if "avx512_bf16" in have else ""
        return "avx512" + (f"+{extra}" if extra else "")
    return next((f for f in ("avx2", "avx", "sse4_2") if f in have), "")


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; the platform's processor string elsewhere): equal-time
    numbers are costs of one machine, so a table names it."""
    import platform
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


#: the instruction-set flags that change what a CPU's kernels run (Dr.Jit's LLVM vector width, PyTorch's
#: GEMM paths): the summary of a machine's flags beside its model
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni",
             "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8")


def cpu_flags() -> list[str]:
    """The CPU's :data:`ISA_FLAGS` that /proc/cpuinfo lists ([] where it is not readable)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return [f for f in ISA_FLAGS if f in have]
    except OSError:
        pass
    return []


def gpu_model() -> str:
    """The CUDA device's name, from torch when it is importable, else "GPU"."""
    try:
        import torch
        if torch.cuda.is_available():
            return torch.cuda.get_device_name(0)
    except Exception:  # noqa: BLE001 - a name is decoration, never a reason to fail a run
        pass
    return "GPU"


def git_revision() -> dict:
    """Commit and dirty flag of the checkout this code runs from (None outside git); dirty means
    tracked files outside ``results/`` differ from the commit."""
    import subprocess
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        # results/ is output: a published experiment's tracked tables, rewritten by the sweep that
        # publishes the next one, do not make that sweep's code dirty
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                     ":(exclude)results"], cwd=root,
                                    capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}
