"""Suite-wide set-up and the fixtures several test packages share.

The checkout and ``tests/`` go on the path, so the project imports as installed and the shared test
code as ``helpers.*``. Fixtures: ``scenes`` (a built-in scene loaded once per resolution for the whole
session: loading and building its acceleration structure is the cost, and no test modifies a scene),
``make_experiment`` (a config text written to the test's folder and loaded, as a user's YAML would be)
and ``base_config`` (the tiny experiment every sweep test starts from, defined once in
``helpers/configs.py``). References are cached on disk by the harness itself (``results/references``),
so every test that asks for the same scene, size and spp shares one render.
"""
import os
import sys

TESTS = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(TESTS))
sys.path.insert(0, TESTS)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def scenes():
    """``scenes(name, width, height)``: the Mitsuba scene, loaded once per (name, size) per session."""
    from harness.render import loading
    cache = {}

    def load(name: str, width: int | None = None, height: int | None = None):
        key = (name, width, height)
        if key not in cache:
            cache[key] = loading.load(name, width, height)[0]
        return cache[key]
    return load


@pytest.fixture
def base_config() -> str:
    from helpers.configs import BASE
    return BASE


@pytest.fixture
def make_experiment(tmp_path):
    """``make_experiment(text)``: the config written to ``tmp_path/c.yaml`` and loaded (validated)."""
    from harness.experiment import config

    def make(text: str, name: str = "c.yaml"):
        path = tmp_path / name
        path.write_text(text)
        return config.load(str(path))
    return make
