"""The GPU check's parts that run anywhere: the step plan fits its budget, and the Mitsuba wheel loses
only the variants the check does not use (the wheels must fit what travels to a GPU machine)."""
from __future__ import annotations

import zipfile

from harness.checks import gpu


def test_the_steps_fit_eight_minutes_and_cover_every_neural_method(tmp_path):
    plan = gpu.steps(str(tmp_path))
    assert sum(allowed for *_, allowed in plan) <= 480
    names = [name for name, *_ in plan]
    assert names[0] == "gpu tests" and "bench tracer" in names
    assert all(f"bench neural {m}" in names for m in ("df-l", "npm", "nis"))
    assert all(cmd[cmd.index("--variant") + 1] == "cuda_ad_rgb" for name, cmd, *_ in plan if name.startswith("bench"))


def test_slimming_the_mitsuba_wheel_drops_other_variants_and_their_record_lines(tmp_path):
    wheel = tmp_path / "mitsuba-3.9.1-cp312-cp312-manylinux_2_28_x86_64.whl"
    names = ["mitsuba/cuda_ad_rgb.cpython-312-x86_64-linux-gnu.so", "mitsuba/llvm_ad_rgb.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/scalar_rgb.cpython-312-x86_64-linux-gnu.so", "mitsuba/cuda_ad_spectral.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/llvm_ad_mono_polarized.cpython-312-x86_64-linux-gnu.so", "mitsuba/scalar_spectral.cpython-312-x86_64-linux-gnu.so",
             "mitsuba/mitsuba_ext.cpython-312-x86_64-linux-gnu.so", "mitsuba/plugins/path.so", "mitsuba/__init__.py"]
    with zipfile.ZipFile(wheel, "w") as z:
        for n in names:
            z.writestr(n, b"x" * 1000)
        z.writestr("mitsuba-3.9.1.dist-info/RECORD", "".join(f"{n},sha256=abc,1000\n" for n in names)
                   + "mitsuba-3.9.1.dist-info/RECORD,,\n")
    before, after = gpu.slim_mitsuba_wheel(str(wheel))
    with zipfile.ZipFile(wheel) as z:
        kept = set(z.namelist())
        record = z.read("mitsuba-3.9.1.dist-info/RECORD").decode()
    gone = {n for n in names if "spectral" in n or "mono" in n}
    assert kept == (set(names) - gone) | {"mitsuba-3.9.1.dist-info/RECORD"} and after < before
    assert all(n not in record for n in gone) and all(n in record for n in set(names) - gone)
