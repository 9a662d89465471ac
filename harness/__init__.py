"""The harness: one engine, experiments on it, reports of them, checks of it all.

Packages, each importing only those listed after it (``tests/test_imports.py`` holds this):

* ``cli`` (``python -m harness``) -> ``checks``, ``bench`` -> ``report`` -> ``experiment`` -> ``render``
  and ``methods`` -> ``methods.base`` (the guide contract).
* ``render``: the engine (Mitsuba start-up, scene loading and analysis, the tracer, training records).
* ``experiment``: configs, seeds, budgets, one cell's schedule, the store, sweeps (local and Ray),
  references, provenance.
* ``report``: tables, plots and the HTML page of an experiment folder; budget curves.
* ``checks``: the registry contract, the stress suite, the harness's own robustness, the CI gate.
* ``bench``: pass timings and each guide's roofline.
* ``errors``, ``files``, ``metrics``, ``flip``: leaves any layer may use (the one user error type,
  atomic writes and EXR files, image error metrics, HDR-FLIP).
"""
