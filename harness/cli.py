"""``python -m harness``: references, the tracer benchmark and the PT reproduction run.

User errors (a missing scene, a bad spp, an unknown variant, ...) print one line ``error: ...`` on
stderr and exit with status 2, before any work starts and without a traceback. A results file that
cannot be written once work has started (disk full, folder turned read-only) prints one line too and
exits with status 1; the finished cells are kept and a rerun resumes.
"""
from __future__ import annotations

import argparse
import sys

from harness.errors import UserError


def _positive(name):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got '{text}'") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be positive, got {value}")
        return value
    return parse


def _max_depth(text):
    value = int(text)
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(f"--max-depth must be -1 (unbounded) or >= 1, got {value}")
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other user error
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m harness", description=__doc__.splitlines()[0])
    p.add_argument("--variant", help="Mitsuba variant (default: $GUIDING_VARIANT, else cuda_ad_rgb if a GPU, else llvm_ad_rgb)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    ref = sub.add_parser("reference", help="render (or reuse) a native-path reference EXR")
    ref.add_argument("scene", help="built-in scene name or path to a Mitsuba 3 XML file")
    ref.add_argument("--spp", type=_positive("--spp"), default=4096)
    ref.add_argument("--width", type=_positive("--width"))
    ref.add_argument("--height", type=_positive("--height"))
    ref.add_argument("--max-depth", type=_max_depth, default=7,
                     help="Mitsuba convention: scattering events + 1 (default 7 = 6 events)")
    ref.add_argument("--out", help="reference folder (default results/references)")

    sc = sub.add_parser("scene", help="print a scene's features (lobes, emitters, bounds, NEE)")
    sc.add_argument("scene", help="built-in scene name or path to a Mitsuba 3 XML file")
    sc.add_argument("--json", action="store_true")

    bench = sub.add_parser("bench", help="benchmarks")
    bsub = bench.add_subparsers(dest="bench", required=True, parser_class=_Parser)
    bs = bsub.add_parser("scenes", help="native path time and PT relMSE at 64 spp for every built-in scene")
    bs.add_argument("--spp", type=_positive("--spp"), default=64)
    bs.add_argument("--reference-spp", type=_positive("--reference-spp"), default=2048)
    bs.add_argument("--max-depth", type=_max_depth, default=7)
    bs.add_argument("--scale", type=float, default=1.0, help="multiplies the default resolutions")
    bs.add_argument("--json", action="store_true", help="last line: one JSON object")
    bm = bsub.add_parser("method", help="a guide's sample+pdf throughput, tree build time and memory")
    bm.add_argument("method", help="registry name (ppg)")
    bm.add_argument("--scene", default="door")
    bm.add_argument("--train-passes", type=_positive("--train-passes"), default=7)
    bm.add_argument("--spp", type=_positive("--spp"), default=4, help="spp per training pass")
    bm.add_argument("--rounds", type=_positive("--rounds"), default=5,
                    help="interleaved rounds of the guiding-only pass against PT's (its roofline)")
    bm.add_argument("--save", metavar="FOLDER", help="write the result (with command and provenance) into FOLDER/bench/, where `harness report FOLDER` shows it")
    bm.add_argument("--json", action="store_true")
    bd = bsub.add_parser("neural", aliases=["df"], help="a neural guide's cost tables: per-op ms (Table 2), "
                         "run-time split (3), memory (4), guiding-only cost vs PT")
    bd.add_argument("method", nargs="?", default="df-l", help="df-l, df-n, df-l-nc, npm, nis")
    bd.add_argument("--compare", nargs="*", default=[], metavar="METHOD",
                    help="other methods whose guiding-only passes are timed in the same rounds (e.g. df-l, or "
                         "df-l:inference=torch for a method with options)")
    bd.add_argument("--scene", default="door")
    bd.add_argument("--train-passes", type=_positive("--train-passes"), default=8)
    bd.add_argument("--spp", type=_positive("--spp"), default=4, help="spp per pass")
    bd.add_argument("--rounds", type=_positive("--rounds"), default=5)
    bd.add_argument("--repeats", type=_positive("--repeats"), default=3, help="calls per Table 2 timing")
    bd.add_argument("--batches", type=_positive("--batches"), nargs="+", default=[2 ** k for k in range(14, 19)],
                    help="Table 2's batch sizes (default 2^14 ... 2^18)")
    bd.add_argument("--scale", type=float, default=1.0, help="multiplies the scene's resolution (Table 4 at two sizes)")
    bd.add_argument("--max-paths", type=_positive("--max-paths"), default=None,
                    help="the tracer's paths per chunk (default: TracerConfig's)")
    bd.add_argument("--save", metavar="FOLDER", help="write the result (with command and provenance) into FOLDER/bench/, where `harness report FOLDER` shows it")
    bd.add_argument("--json", action="store_true")
    bt = bsub.add_parser("tracer", help="native path vs our PT, interleaved in one process")
    bt.add_argument("--scene", default="cornell-box")
    bt.add_argument("--width", type=_positive("--width"), default=320)
    bt.add_argument("--height", type=_positive("--height"), default=180)
    bt.add_argument("--spp", type=_positive("--spp"), default=64)
    bt.add_argument("--max-depth", type=_max_depth, default=7,
                    help="Mitsuba convention: scattering events + 1 (default 7 = 6 events)")
    bt.add_argument("--rounds", type=_positive("--rounds"), default=7)
    bt.add_argument("--wavefront", action="store_true", help="also time the wavefront execution path")
    bt.add_argument("--json", action="store_true", help="last line: one JSON object")

    run = sub.add_parser("run", help="run (or resume) an experiment sweep from a YAML config")
    run.add_argument("config", nargs="+", help="YAML config(s), see harness/experiment/config.py and configs/")
    run.add_argument("--out", help="output folder (default results/<name>; only with one config)")
    run.add_argument("--quiet", action="store_true", help="no progress bars or per-run lines (CI)")
    run.add_argument("--no-report", action="store_true", help="skip writing the tables and plots")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key (YAML value; dots for nesting), e.g. --set preset=paper --set scale=4")
    run.add_argument("--executor", choices=["local", "ray"], help="where cells run (default: the config's, else local)")
    run.add_argument("--ray-address", help="Ray cluster address (default: $RAY_ADDRESS, else a local cluster)")
    run.add_argument("--dry-run", action="store_true", help="list the cells that would run and those already "
                     "stored, the references to render and an estimated wall time; renders and writes nothing")

    cv = sub.add_parser("curve", help="relMSE against the budget: the config run once per budget, log-log plot and "
                        "the budget from which each method beats PT")
    cv.add_argument("config", help="YAML config (its own budget is replaced by each of these)")
    group = cv.add_mutually_exclusive_group(required=True)
    group.add_argument("--spp", type=_positive("--spp"), nargs="+", help="spp budgets, e.g. 64 128 256 512")
    group.add_argument("--seconds", type=float, nargs="+", help="time budgets in seconds")
    cv.add_argument("--out", help="output folder (default results/<name>-curve; one sub-folder per budget)")
    cv.add_argument("--quiet", action="store_true", help="no progress bars or per-run lines")
    cv.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key, as in run")

    st = sub.add_parser("stress", help="every method against numerical stress cases (bad records, degenerate "
                        "scenes, extreme lights): one pass/fail table with the counts")
    st.add_argument("--methods", nargs="+", default=None, help="registry names (default: every registered method)")
    st.add_argument("--quick", action="store_true", help="a subset of the cases (the fast test suite's)")
    st.add_argument("--long", type=_positive("--long"), default=24, help="passes of the long-training case")
    st.add_argument("--out", help="output folder (default results/stress)")
    st.add_argument("--robustness", action="store_true", help="also the harness's own cases: 30+ bad inputs, "
                    "SIGKILL and resume, corrupt cells, a read-only and a full disk (a few minutes)")
    st.add_argument("--sensitivity", action="store_true", help="instead of the cases: the smallest pdf error each "
                    "sampler check of the contract detects with 95%% power, on fitted guides made wrong on purpose")

    pub = sub.add_parser("publish", help="run (or resume) the published experiments (configs/published.yaml) "
                         "into results/published/, their reports, and the index of which are current or stale")
    pub.add_argument("--only", nargs="+", metavar="NAME", help="only these published experiments")
    pub.add_argument("--dry-run", action="store_true", help="each one's cells (done / to run, estimated time) and "
                     "state; renders and writes nothing")
    pub.add_argument("--quiet", action="store_true", help="no progress bars or per-run lines")
    pub.add_argument("--manifest", default=None, help="the list of published configs (default configs/published.yaml)")
    pub.add_argument("--out", default=None, help="the published results folder (default results/published)")

    rep = sub.add_parser("report", help="tables (Markdown, CSV, LaTeX), ranking and plots of an experiment folder")
    rep.add_argument("folder")

    gc = sub.add_parser("gpu-check", help="the gpu-marked tests and the benchmarks on cuda_ad_rgb, into one folder "
                        "(one error line without a CUDA device)")
    gc.add_argument("--out", default="results/gpu-check")
    gc.add_argument("--budget", type=float, default=480.0, help="seconds for all steps together (default 8 minutes)")
    th = sub.add_parser("thresholds", help="derive CI relMSE thresholds from several seeds of a config")
    th.add_argument("config")
    th.add_argument("--seeds", type=_positive("--seeds"), default=6)
    th.add_argument("--out", default=None, help="thresholds file (default: the config's 'thresholds' sibling)")
    th.add_argument("--methods", nargs="+", default=None,
                    help="re-derive only these methods' thresholds and keep the file's other entries")
    th.add_argument("--code-paths", nargs="+", default=None, metavar="PATH",
                    help="the float code paths the seeds run under (default: all of harness/checks/regress.py's "
                         "CODE_PATHS: default native-off one-thread generic-isa)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "gpu-check":   # before any variant is chosen: it needs cuda_ad_rgb or nothing
            from harness.checks import gpu
            return gpu.run(args.out, args.budget)
        from harness.render import backend
        backend.init(args.variant)
        if args.command == "reference":
            return _reference(args)
        if args.command == "scene":
            return _scene(args)
        if args.command == "bench" and args.bench == "scenes":
            from harness.bench.passes import bench_scenes
            return bench_scenes(args)
        if args.command == "bench" and args.bench in ("neural", "df"):
            from harness.bench.passes import bench_neural
            return bench_neural(args)
        if args.command == "bench" and args.bench == "method":
            from harness.bench.passes import bench_method
            return bench_method(args)
        if args.command == "bench" and args.bench == "tracer":
            from harness.bench.passes import bench_tracer
            return bench_tracer(args)
        if args.command == "run":
            return _run(args)
        if args.command == "curve":
            from harness.report import curve
            kind, budgets = ("spp", args.spp) if args.spp else ("seconds", args.seconds)
            curve.run_curve(args.config, kind, budgets, _overrides(args.set), args.out, quiet=args.quiet)
            return 0
        if args.command == "stress":
            from harness.checks import stress
            if args.sensitivity:
                from harness.checks import sensitivity
                folder = sensitivity.run_sensitivity(tuple(args.methods or ("ppg", "npm", "df-l")), out=args.out)
                print(f"sensitivity table: {folder}/sensitivity.md (.csv)")
                return 0
            folder = stress.run_stress(args.methods, quick=args.quick, out=args.out, long_passes=args.long,
                                       robustness=args.robustness)
            print(f"stress table: {folder}/table.md (.csv)")
            return 0
        if args.command == "report":
            return _report(args.folder)
        if args.command == "publish":
            from harness.report import publish
            return publish.publish(args.manifest or publish.MANIFEST, args.out or publish.RESULTS, args.only,
                                   dry_run=args.dry_run, quiet=args.quiet)
        if args.command == "thresholds":
            from harness.checks import regress
            path = regress.derive_thresholds(args.config, args.seeds, args.out, args.methods,
                                             tuple(args.code_paths or regress.CODE_PATHS))
            print(f"thresholds: {path}")
            return 0
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        from harness.files import WRITE_ERRNOS
        if exc.errno not in WRITE_ERRNOS:
            raise
        message = exc.strerror if exc.filename is None else f"cannot write {exc.filename}: {exc.strerror}"
        print(f"error: {message}", file=sys.stderr)
        return 1
    except ValueError as exc:  # config errors (unknown keys, bad values) are user errors too
        from methods.base import ConfigError
        if isinstance(exc, ConfigError):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise
    return 1


def _reference(args) -> int:
    from harness.experiment import reference
    from harness.render import loading
    scene, desc = loading.load(args.scene, args.width, args.height)
    kwargs = {"folder": args.out} if args.out else {}
    image, meta, status = reference.get_reference(args.scene, max_depth=args.max_depth, spp=args.spp,
                                                  scene=scene, desc=desc, **kwargs)
    path = reference.reference_path(desc["name"], meta["width"], meta["height"], meta["max_depth"],
                                    args.out or reference.DEFAULT_DIR)
    print(f"{status}: {path} ({meta['width']}x{meta['height']}, max_depth {meta['max_depth']}, {meta['spp']} spp, "
          f"own error (floor) {float(meta.get(reference.FLOOR_KEY, 'nan')):.3g} relMSE)")
    return 0


def _scene(args) -> int:
    import json
    from harness.render import analysis, loading
    scene, desc = loading.load(args.scene)
    report = analysis.analyze(scene)
    w, h = (int(v) for v in scene.sensors()[0].film().crop_size())
    print(report.to_text(f"{desc['name']} ({desc['kind']}, {w}x{h})"))
    if args.json:
        print(json.dumps(report.to_dict()))
    return 0


def _run(args) -> int:
    import os

    from harness.experiment import config, sweep
    if args.out and len(args.config) > 1:
        raise UserError("--out needs exactly one config")
    overrides = _overrides(args.set)
    if args.executor or args.ray_address:
        executor = dict(overrides.get("executor") or {}) if isinstance(overrides.get("executor"), dict) else {}
        executor.update({"type": args.executor or "ray"}, **({"address": args.ray_address} if args.ray_address else {}))
        overrides["executor"] = executor
    experiments = [config.load(path, overrides) for path in args.config]  # all validated before any work
    if any(e.executor["type"] == "ray" for e in experiments):
        from harness.experiment.ray_executor import import_ray
        import_ray()  # one error line before any work where Ray is missing
    if args.dry_run:
        return _dry_run(experiments, args.out)
    status = 0
    for exp in experiments:
        try:
            folder = sweep.run_experiment(exp, args.out, quiet=args.quiet)
        except sweep.CellsFailed as exc:  # the others finished: tables from them, then status 1
            folder = os.path.abspath(args.out or os.path.join(config.ROOT, "results", exp.name))
            print(f"error: {exc}", file=sys.stderr)
            status = 1
        if not args.no_report:
            _report(folder)
    return status


def _dry_run(experiments, out) -> int:
    from harness.experiment import plan
    earlier: dict = {}   # a reference the first experiment renders, the next ones find cached
    plans = [plan.plan_experiment(exp, out, earlier) for exp in experiments]  # every check before any line
    for p in plans:
        print(plan.format_plan(p))
    if len(plans) > 1:
        print(plan.format_total(plans))
    return 0


def _report(folder) -> int:
    import os
    from harness.report import curve
    from harness.report.write import write_report
    budgets = curve.budget_folders(folder)
    if not os.path.isdir(os.path.join(folder, "cells")) and budgets:
        for sub in budgets:   # a budget curve: each budget's tables (no page where none was kept), then the curve
            write_report(sub, new_page=False)
        paths = curve.write_curve(folder, budgets)
        print(f"curve: {paths['md']} (.csv), plots: {', '.join(paths['plots'])}; tables of {len(budgets)} budgets")
        return 0
    if not os.path.isdir(os.path.join(folder, "cells")):
        raise UserError(f"{folder} is not an experiment folder (no cells/) nor a budget curve's (no spp-N/ or seconds-S/ with cells/)")
    paths = write_report(folder)
    print(f"tables: {paths['table_md']} (.csv, .tex), ranking: {paths['ranking']}, "
          f"plots: {os.path.join(folder, 'plots')}, page: {paths['html']}")
    return 0


def _overrides(items) -> dict:
    import yaml
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"--set expects KEY=VALUE, got '{item}'")
        key, value = item.split("=", 1)
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        try:
            node[parts[-1]] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise UserError(f"--set {key}: cannot parse value '{value}'") from None
    return out
