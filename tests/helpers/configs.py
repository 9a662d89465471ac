"""The small real configs the suite's sweeps share (tiny images, few spp), written once.

:func:`tiny_config` is the base every sweep test starts from; a test names only what it changes, and
may edit the text further (``.replace("budget: {spp: 16}", ...)``): the keys come one per line in a
fixed order."""

DEFAULTS = {"name": "t", "scenes": "[cornell-box]", "methods": "[pt]", "budget": "{spp: 16}", "spp_per_pass": 4,
            "runs": 1, "width": 16, "height": 16, "tracer": None, "metrics": "{reference_spp: 64}"}


def tiny_config(**keys) -> str:
    """YAML of a one-scene, 16x16, 16-spp experiment with ``keys`` replacing the defaults (None: left out)."""
    unknown = set(keys) - set(DEFAULTS)
    assert not unknown, f"not a tiny_config key: {sorted(unknown)}"
    merged = {**DEFAULTS, **keys}
    return "".join(f"{k}: {v}\n" for k, v in merged.items() if v is not None)


#: the default experiment (PT on the Cornell box)
BASE = tiny_config()

#: a two-method, two-seed sweep of the Cornell box at 16x16: a real store, tables, a page
CONFIG = tiny_config(name="c", methods="[pt, ppg]", runs=2)
