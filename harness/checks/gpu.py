"""``python -m harness gpu-check``: everything the project claims for a CUDA device, in one short run.

On a machine with a CUDA device (``make gpu-check`` first installs the wheels carried with the tree,
since such a machine may reach no package index): the ``gpu``-marked tests on ``cuda_ad_rgb`` (PT
against native ``path`` for equal seeds, every registered method through the registry contract, one
small sweep), then ``bench tracer`` and ``bench neural`` for every neural method. Each step runs as its
own process under a time limit, so that the whole fits its budget (8 minutes by default) and a hung
step cannot take the others with it; its output goes to one file in the output folder, beside
``provenance.json`` and ``summary.md`` (step, status, seconds). Without a CUDA device it stops before
any step with one error line saying what is missing.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from harness.errors import UserError

NEURAL = ("df-l", "npm", "nis")


def steps(out: str) -> list[tuple[str, list[str], str, int]]:
    """(name, command, output file, seconds allowed), in the order they run."""
    py = sys.executable
    out_file = lambda name: os.path.join(out, name)  # noqa: E731
    plan = [("gpu tests", [py, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider", "tests/gpu"],
             out_file("pytest.log"), 240),
            ("bench tracer", [py, "-m", "harness", "--variant", "cuda_ad_rgb", "bench", "tracer", "--scene",
                              "cornell-box", "--width", "640", "--height", "360", "--spp", "64", "--json"],
             out_file("bench-tracer.json"), 60)]
    for m in NEURAL:
        plan.append((f"bench neural {m}", [py, "-m", "harness", "--variant", "cuda_ad_rgb", "bench", "neural", m,
                                           "--scene", "door", "--train-passes", "4", "--rounds", "3", "--json"],
                     out_file(f"bench-neural-{m}.json"), 60))
    return plan


def require_cuda() -> str:
    """The CUDA device's name, or a UserError saying what is missing (before any work)."""
    from harness.render import backend
    if not backend.cuda_available():
        raise UserError("gpu-check needs a CUDA device: libcuda.so.1 does not load or reports no device "
                        "(run it on a GPU machine: make gpu-check)")
    try:
        import mitsuba as mi
        mi.set_variant("cuda_ad_rgb")
    except Exception as exc:  # noqa: BLE001 - any failure of the variant is the one line
        raise UserError(f"gpu-check: Mitsuba's cuda_ad_rgb variant cannot start: {str(exc).splitlines()[0]}") from None
    from harness.experiment.provenance import gpu_model
    return gpu_model()


def run(out: str, budget_seconds: float = 480.0) -> int:
    """Run every step into ``out``; returns 0 when every step passed, 1 otherwise."""
    device = require_cuda()
    os.makedirs(out, exist_ok=True)
    from harness.experiment.config import ROOT
    from harness.experiment.provenance import provenance
    from harness.files import write_atomic
    env = dict(os.environ, GUIDING_VARIANT="cuda_ad_rgb")
    write_atomic(os.path.join(out, "provenance.json"), json.dumps({**provenance(), "gpu": device}, indent=1, default=str))
    t_start, rows = time.perf_counter(), []
    for name, cmd, target, allowed in steps(out):
        left = budget_seconds - (time.perf_counter() - t_start)
        if left < 10:
            rows.append((name, "not run (budget spent)", 0.0))
            continue
        t0 = time.perf_counter()
        try:
            done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=min(allowed, left))
            status = "ok" if done.returncode == 0 else f"failed (status {done.returncode})"
            text = done.stdout + ("\n--- stderr ---\n" + done.stderr if done.stderr.strip() else "")
        except subprocess.TimeoutExpired as exc:
            out_so_far = exc.stdout or ""   # bytes on some Python versions even with text=True
            status = f"timed out after {min(allowed, left):.0f} s"
            text = out_so_far.decode(errors="replace") if isinstance(out_so_far, bytes) else out_so_far
        write_atomic(target, text)
        rows.append((name, status, time.perf_counter() - t0))
        print(f"gpu-check: {name}: {status} ({rows[-1][2]:.0f} s)", file=sys.stderr, flush=True)
    lines = [f"# gpu-check on {device}", "", "| step | status | seconds |", "|---|---|---|"]
    lines += [f"| {n} | {s} | {t:.1f} |" for n, s, t in rows]
    write_atomic(os.path.join(out, "summary.md"), "\n".join(lines) + "\n")
    return 0 if all(s == "ok" for _, s, _ in rows) else 1


#: Mitsuba variants a GPU check uses: the CUDA one, and the two a CPU run of the same tree may pick
KEEP_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")


def slim_mitsuba_wheel(path: str, keep=KEEP_VARIANTS) -> tuple[int, int]:
    """Rewrite a Mitsuba wheel in place without the extension modules of the variants not in ``keep``
    (and their lines in RECORD), so that it fits what travels to a GPU machine. Returns the sizes in
    bytes before and after."""
    import re
    import zipfile
    before = os.path.getsize(path)
    variant = re.compile(r"^mitsuba/((?:scalar|llvm|cuda)(?:_ad)?_\w+?)\.cpython-[^/]+\.so$")

    def dropped(name: str) -> bool:
        m = variant.match(name)
        return bool(m) and m.group(1) not in keep
    tmp = path + ".tmp"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            if dropped(item.filename):
                continue
            data = src.read(item.filename)
            if item.filename.endswith(".dist-info/RECORD"):
                data = "".join(line for line in data.decode().splitlines(keepends=True)
                               if not dropped(line.split(",", 1)[0])).encode()
            dst.writestr(item, data)
    os.replace(tmp, path)
    return before, os.path.getsize(path)
