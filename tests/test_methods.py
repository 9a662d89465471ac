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
    assert issubclass(cls, Guide) and cls.name == name
    guide = methods.create(name)
    assert set(guide.record_fields) <= RECORD_FIELDS
    with pytest.raises(ConfigError, match="unknown key 'definitely_not_a_key'"):
        methods.create(name, {"definitely_not_a_key": 1})


def test_unknown_method_names_close_matches():
    with pytest.raises(KeyError, match="did you mean pt"):
        methods.get("ptt")


def test_pt_is_the_bsdf_only_guide():
    pt = methods.create("pt")
    assert pt.bsdf_only and not pt.host and not pt.needs_training
