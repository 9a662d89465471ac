"""Contract tests over the method registry (every registered method must pass them)."""
from __future__ import annotations

import subprocess
import sys

import pytest

import methods
from methods.base import RECORD_FIELDS, ConfigError, Guide


def test_registry_is_lazy_and_pt_never_imports_torch():
    code = ("import sys; import methods; methods.get('pt'); "
            "assert 'torch' not in sys.modules, 'torch imported'; print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


@pytest.mark.parametrize("name", methods.names())
def test_every_method_builds_and_rejects_unknown_keys(name):
    cls = methods.get(name)
    assert issubclass(cls, Guide)
    guide = methods.create(name)
    assert guide.name == name and methods.REGISTRY[name].about
    assert set(guide.record_fields) <= RECORD_FIELDS
    for key, value in methods.defaults(name).items():     # a variant is its class with these defaults
        assert getattr(guide.config, key) == value
    with pytest.raises(ConfigError, match="unknown key 'definitely_not_a_key'"):
        methods.create(name, {"definitely_not_a_key": 1})


def test_unknown_method_names_close_matches():
    with pytest.raises(KeyError, match="did you mean pt"):
        methods.get("ptt")


def test_pt_is_the_bsdf_only_guide():
    pt = methods.create("pt")
    assert pt.bsdf_only and not pt.host and not pt.needs_training


def test_variants_are_registry_entries_not_subclasses():
    assert methods.get("vapg") is methods.get("ppg")
    assert methods.get("df-n") is methods.get("df-l") is methods.get("df-l-nc")
    assert methods.create("vapg").config.distribution == "full"
    assert methods.create("vapg", {"distribution": "simple"}).config.distribution == "simple"  # overrides win
