"""Configs read the registry: ``methods: all`` (optionally with ``except:``) picks up every registered
method, so ci.yaml and the sweep configs need no edit when a method lands; CI names a method that has
no threshold."""
from __future__ import annotations

import pandas as pd
import pytest

import methods
from harness.experiment import config
from harness.checks import regress
from harness.errors import UserError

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


def test_thresholds_for_some_methods_keep_the_other_entries(tmp_path, monkeypatch):
    """``thresholds --methods npm`` re-derives the named methods only (a method that landed) and keeps
    every other entry of the file exactly; a method the config does not run is one clear error."""
    import yaml

    from harness.experiment import sweep
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("name: tiny\nscenes: [furnace]\nmethods: [pt, ppg]\nbudget: {spp: 8}\nruns: 1\n")
    old = {"furnace": {"pt": {"threshold": 9.0, "mean": 1.0, "std": 0.1, "seeds": 6},
                       "ppg": {"threshold": 7.0, "mean": 2.0, "std": 0.2, "seeds": 6}},
           "door": {"pt": {"threshold": 5.0, "mean": 3.0, "std": 0.3, "seeds": 6}}}
    (tmp_path / "tiny-thresholds.yaml").write_text(yaml.safe_dump(old))
    ran = {}

    def fake_run(exp, out=None, quiet=False):
        ran["methods"] = [m.label for m in exp.methods]
        folder = tmp_path / "out"
        folder.mkdir(exist_ok=True)
        pd.DataFrame([{"scene": "furnace", "method": "ppg", "seed": s, "relmse": v}
                      for s, v in enumerate([0.1, 0.2, 0.3])]).to_csv(folder / "runs.csv", index=False)
        return str(folder)

    monkeypatch.setattr(sweep, "run_experiment", fake_run)
    path = regress.derive_thresholds(str(cfg), seeds=3, only=["ppg"], code_paths=("default",))
    new = yaml.safe_load(open(path))
    assert ran["methods"] == ["ppg"]
    assert new["furnace"]["pt"] == old["furnace"]["pt"] and new["door"] == old["door"]
    assert new["furnace"]["ppg"]["seeds"] == 3 and abs(new["furnace"]["ppg"]["mean"] - 0.2) < 1e-12
    with pytest.raises(UserError, match="nis"):
        regress.derive_thresholds(str(cfg), seeds=3, only=["nis"])


def test_every_code_path_changes_what_it_claims_to():
    """The code paths the thresholds cover really switch the float code: under 'generic-isa' PyTorch
    dispatches its non-vector kernels (a reduction of a million floats sums to other last bits), under
    'native-off' the C grid kernels are off, under 'one-thread' PyTorch runs one thread."""
    import os
    import subprocess
    import sys
    probe = ("import torch; from methods.blocks import native; torch.manual_seed(0); x = torch.randn(1000003); "
             "print(torch.backends.cpu.get_cpu_capability(), torch.get_num_threads(), native.library() is not None, "
             "repr(float(x.sum())))")
    out = {}
    for name, env in regress.CODE_PATHS.items():
        done = subprocess.run([sys.executable, "-c", probe], env=dict(os.environ, **env), cwd=config.ROOT,
                              capture_output=True, text=True, check=True)
        out[name] = done.stdout.split()
    assert out["generic-isa"][0] == "DEFAULT" != out["default"][0]
    assert out["generic-isa"][3] != out["default"][3]
    assert out["one-thread"][1] == "1"
    assert out["native-off"][2] == "False" and out["default"][2] == "True"


def test_thresholds_pool_the_seeds_of_every_code_path(tmp_path):
    import os
    """A non-default code path runs in a child process with its environment; the file pools its values
    with the default's and records how many code paths and seeds each entry covers."""
    import yaml
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(BASE.replace("furnace", "cornell-box") + "methods: [pt]\nruns: 1\n")
    path = regress.derive_thresholds(str(cfg), seeds=2, code_paths=("default", "one-thread"),
                                     out=str(tmp_path / "th.yaml"), work=str(tmp_path / "runs"))
    assert sorted(os.listdir(tmp_path / "runs")) == ["default", "one-thread"]
    entry = yaml.safe_load(open(path))["cornell-box"]["pt"]
    assert entry["code_paths"] == 2 and entry["seeds"] == 2
    assert entry["threshold"] >= 1.5 * entry["max"] > 0
    with pytest.raises(UserError, match="unknown code path"):
        regress.derive_thresholds(str(cfg), seeds=2, code_paths=("default", "avx9"))


def test_make_reproduce_runs_every_method_at_budgets_where_the_guides_learn():
    """``make reproduce``'s configs (read from the Makefile's recipe): every registered method, equal spp
    at >= 256 spp and equal time at >= 60 s per cell, >= 2 seeds (the paired ratio to PT needs two), so
    that its tables show the methods after training rather than their first pass."""
    import os
    import re
    with open(os.path.join(config.ROOT, "Makefile")) as fh:
        recipe = next(line for line in fh if "-m harness run" in line and "configs/" in line)
    paths = re.findall(r"configs/[\w/-]+\.yaml", recipe)
    exps = {e.budget_kind: e for e in (config.load(os.path.join(config.ROOT, p)) for p in paths)}
    assert set(exps) == {"spp", "seconds"}, paths
    assert exps["spp"].budget >= 256 and exps["seconds"].budget >= 60
    for e in exps.values():
        assert e.runs >= 2 and [m.method for m in e.methods] == methods.names(), e.name
