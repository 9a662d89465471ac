"""Configs read the registry: ``methods: all`` (optionally with ``except:``) picks up every registered
method, so ci.yaml and the sweep configs need no edit when a method lands; CI names a method that has
no threshold."""
from __future__ import annotations

import pandas as pd
import pytest

import methods
from harness import config, regress
from harness.backend import UserError

BASE = """name: t
scenes: [furnace]
budget: {spp: 8}
spp_per_pass: 4
width: 8
height: 8
"""


def _load(tmp_path, methods_yaml):
    p = tmp_path / "c.yaml"
    p.write_text(BASE + f"methods: {methods_yaml}\n")
    return config.load(str(p))


def test_methods_all_is_the_registry(tmp_path):
    assert [m.method for m in _load(tmp_path, "all").methods] == methods.names()


def test_methods_all_except(tmp_path):
    exp = _load(tmp_path, "{all: true, except: [df-l-nc, vapg]}")
    assert [m.method for m in exp.methods] == [n for n in methods.names() if n not in ("df-l-nc", "vapg")]


def test_all_entry_in_a_list_keeps_explicit_entries(tmp_path):
    exp = _load(tmp_path, "[all, {method: ppg, label: ppg-learned, config: {selection: learned}}]")
    labels = [m.label for m in exp.methods]
    assert labels == methods.names() + ["ppg-learned"]


@pytest.mark.parametrize("text,match", [("{all: true, except: [nope]}", "unregistered methods \\['nope'\\]"),
                                        ("{all: false}", "all: true"), ("{everything: true}", "unknown key")])
def test_bad_all_forms_fail_with_one_line(tmp_path, text, match):
    with pytest.raises(UserError, match=match):
        _load(tmp_path, text)


def test_ci_config_covers_every_registered_method():
    exp = config.load("configs/ci.yaml")
    assert [m.method for m in exp.methods] == methods.names()


def test_ci_names_a_method_without_threshold():
    runs = pd.DataFrame([{"scene": "door", "method": "new-method", "seed": 0, "relmse": 0.1, "status": "ok",
                          "n_nan_pixels": 0, "n_inf_pixels": 0}])
    assert regress.check(runs, {"door": {"pt": {"threshold": 1.0}}}) == [
        "door/new-method: no threshold (run `make thresholds`)"]
