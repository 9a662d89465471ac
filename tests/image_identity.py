"""Before/after image identity of every registered method, for refactors that must not change results.

    python tests/image_identity.py save DIR      # render every method's small cells, write DIR/<method>.npz
    python tests/image_identity.py compare DIR   # render again and compare with what DIR holds

Each cell is a full ``run_cell`` (warm-up, training passes, freeze, render passes, image combination)
at 24x16 on a glossy Cornell box and on the door scene, so the lifecycle, the tracer, the records and
the method's own state all take part. Pure Dr.Jit methods must agree to float noise of the film's
atomic adds (the same cell rendered twice here differs by ~1e-7 relative); torch methods get a looser
tolerance, because a refactor may reorder float sums in a network. Not a pytest test: it is run by
hand around a change and its result goes into the change's note.
"""
from __future__ import annotations

import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

CONFIG = """name: identity
preset: practical
scenes: [cornell-glossy, door]
methods: [{method}]
budget: {{spp: 16}}
spp_per_pass: 4
runs: 1
base_seed: 3
width: 24
height: 16
metrics: {{reference_spp: 16}}
"""
TOLERANCE = {"torch": 2e-3, "drjit": 1e-5}   # max |a - b| / (mean |a| + 1e-3) per image


def render_all(methods: list[str]) -> dict[str, dict[str, np.ndarray]]:
    from harness.experiment import cell, config
    from harness.render import loading
    out = {}
    for method in methods:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "c.yaml")
            with open(path, "w") as f:
                f.write(CONFIG.format(method=method))
            exp = config.load(path)
        images = {}
        for spec in exp.scenes:
            scene, _ = loading.load(spec, exp.width, exp.height)
            ref = np.ones((exp.height, exp.width, 3))
            _, _, image = cell.run_cell(exp, scene, ref, exp.methods[0], exp.seeds()[0])
            images[spec] = image
        out[method] = images
        print(f"rendered {method}", flush=True)
    return out


def main(argv):
    import methods
    if len(argv) < 2 or argv[0] not in ("save", "compare"):
        print(__doc__)
        return 2
    mode, folder = argv[0], argv[1]
    names = argv[2:] or methods.names()
    images = render_all(names)
    if mode == "save":
        os.makedirs(folder, exist_ok=True)
        for name, per_scene in images.items():
            np.savez(os.path.join(folder, f"{name}.npz"), **per_scene)
        return 0
    failed = False
    for name, per_scene in images.items():
        before = np.load(os.path.join(folder, f"{name}.npz"))
        uses_torch = getattr(methods.get(name), "host", False)
        tol = TOLERANCE["torch" if uses_torch else "drjit"]
        for spec, image in per_scene.items():
            a = before[spec]
            err = float(np.max(np.abs(image - a)) / (np.mean(np.abs(a)) + 1e-3))
            ok = err <= tol
            failed |= not ok
            print(f"{name:10s} {spec:16s} max rel diff {err:.3e} (tolerance {tol:g}) {'same' if ok else 'DIFFERENT'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
