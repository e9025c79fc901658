"""``mocomp``: the command line.  It parses, validates and calls library functions.

Exit codes: 0 success, 2 bad input (config, trace file, option out of range), 3 non-finite
results (``predict``/``correlate``: "N of M predictions are not finite", nothing written),
1 anything else.
"""
from __future__ import annotations


# Must be set before JAX initialises (measured: large CPU speed-ups for scans, see README).
from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import argparse  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402


def _cmd_run(args) -> int:
    if args.distributed:  # one process per machine; see experiments/sharding.py
        from .sharding import initialize_distributed

        initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    import jax

    from .runner import compare_with_reference, load_config, run_study

    _, cfg = load_config(args.config, args.set)  # validated (overrides included) before anything
    _, results = run_study(cfg, args.out, resume=args.resume, n_devices=args.devices,
                           restart=args.restart)
    print(results.table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    if jax.process_index() != 0:
        print(f"process {jax.process_index()}: results are written by process 0 under {args.out}/")
        return 0
    print(f"wrote results under {args.out}/")
    line = compare_with_reference(args.out, cfg.name)
    if line:
        print(line)
    return 0


def _cmd_validate_rr(args) -> int:
    from .validate_rr import validate_rr

    validate_rr(args.folder, out_dir=args.out, fmt=args.format, name=args.name)
    return 0


def _or(value, default):
    return default if value is None else value


def _cmd_correlate(args) -> int:
    from .correlate import (RECOMMENDED_INIT_INTERVAL_S, RECOMMENDED_INIT_XRAYS, RECOMMENDED_MODEL,
                            RECOMMENDED_XRAY_EVERY_S, correlate_recording, default_fifo)

    from .correlate import format_summary
    from .predict_csv import NonFiniteOutput

    check_out_file(args.out)
    model = RECOMMENDED_MODEL if args.model is None else args.model
    fifo = default_fifo(model) if args.fifo is None else args.fifo
    try:
        _, summary = correlate_recording(args.internal, args.external, model=model,
                                         xray_every_s=_or(args.xray_every, RECOMMENDED_XRAY_EVERY_S),
                                         fifo=fifo, out=args.out, delta_mm=args.delta,
                                         vel_window_s=args.vel_window, dtype=args.dtype,
                                         init_xrays=_or(args.init_xrays, RECOMMENDED_INIT_XRAYS),
                                         init_interval_s=_or(args.init_interval, RECOMMENDED_INIT_INTERVAL_S),
                                         max_missing=args.max_missing)
    except NonFiniteOutput as e:
        print(f"mocomp: error: {e}", file=sys.stderr)
        return 3
    print(format_summary(summary))
    return 0


def _cmd_mci(args) -> int:
    from .mci_characterize import characterize

    table = characterize(out_dir=args.out, seed=args.seed)
    print(table.to_string(index=False))
    return 0


BENCH_SUITES = {"predictors": "bench", "compare": "bench_compare", "mjx": "bench_mjx", "suite": "bench_suite",
                "fused": "bench_fused_compile", "startup": "bench_startup", "trace": "bench_trace"}


def _cmd_bench(args) -> int:
    import importlib

    return importlib.import_module(f"mocomp.experiments.{BENCH_SUITES[args.suite]}").main(args.args)


def _cmd_plot(args) -> int:
    from .plots import plot_result_set

    for path in plot_result_set(args.result, args.out):
        print(f"wrote {path}")
    return 0


def _cmd_reproduce(args) -> int:
    from . import claims

    table = claims.reproduce(args.out, args.work, only=tuple(args.only))
    print(table[["id", "kind", "paper_value", "ours", "holds"]].to_string(index=False))
    print(claims.summary(table))
    print(f"wrote {args.out}/claims.csv")
    if args.readme and claims.update_readme(table, args.readme):
        print(f"updated the claims table of {args.readme}")
    return 0


def _cmd_list(args) -> int:
    from mocomp.models.predictors import PREDICTORS

    from .registry import STUDIES

    print("studies (kind = ...):")
    for kind, study in sorted(STUDIES.items()):
        print(f"  {kind:22s} {study.summary}")
    from mocomp.models.correlation_models import CORRELATION_MODELS

    print("correlation models (respiratory; mocomp correlate --model):")
    for name, entry in CORRELATION_MODELS.items():
        print(f"  {name:22s} {entry.doc}")
    print("predictors ([predictors.<name>]):")
    for name, (cls, kw) in sorted(PREDICTORS.items()):
        defaults = ", ".join(f"{k.removeprefix('default_')} = {v}" for k, v in kw.items() if k != "name")
        print(f"  {name:22s} {(cls.__doc__ or '').strip().splitlines()[0]}" + (f" ({defaults})" if defaults else ""))
    from mocomp.mocap.template import TEMPLATES

    print("cycle templates (sweep studies: motion.template):")
    for name, (amp, _) in TEMPLATES.items():
        print(f"  {name:22s} {len(amp)}-harmonic mitral-annulus cycle (mocap.template)")
    return 0


def check_out_file(out: str) -> None:
    """Refuse an output file path that is a folder or lies in a folder that cannot be written."""
    import os
    from pathlib import Path

    from .config import ConfigError

    p = Path(out)
    if p.is_dir():
        raise ConfigError(f"--out {out!r} is a folder; give a file name, e.g. {str(p / 'out.csv')!r}")
    parent = p.parent if str(p.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"--out {out!r}: {str(parent)!r} is a file, not a folder")
    if parent.is_dir() and not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out!r}: the folder {str(parent)!r} is not writable")


def _cmd_predict(args) -> int:
    from .predict_csv import NonFiniteOutput, predict_trace

    check_out_file(args.out)

    try:
        predict_trace(args.trace, args.predictor, args.horizon, args.out, init_s=args.init_s,
                      overrides=args.set, dtype=args.dtype, max_missing=args.max_missing)
    except NonFiniteOutput as e:
        print(f"mocomp: error: {e}", file=sys.stderr)
        return 3
    print(f"wrote {args.out}")
    return 0


def _max_missing_argument(parser) -> None:
    from mocomp.mocap.io import MAX_MISSING, MAX_MISSING_RANGE

    parser.add_argument("--max-missing", type=int, default=MAX_MISSING, metavar="N",
                        help=f"dropped samples in a row filled in by linear interpolation (default "
                             f"{MAX_MISSING}, allowed {MAX_MISSING_RANGE[0]} to {MAX_MISSING_RANGE[1]}; "
                             f"a longer gap is refused)")


def _run_arguments(r) -> None:
    r.add_argument("config")
    r.add_argument("--out", default="runs",
                   help="output folder (default: runs, git-ignored; the committed results were "
                        "written with --out results)")
    r.add_argument("--resume", action="store_true", help="continue an interrupted run")
    r.add_argument("--restart", action="store_true",
                   help="discard the finished pieces of an interrupted run and start over")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set eval.trials=10000 (value read as TOML)")
    r.add_argument("--devices", type=int, default=None,
                   help="shard a sweep's trials over this many devices (default: all)")
    r.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() first: one process per machine, trials sharded "
                        "over all of them, files written by process 0")
    r.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="with --distributed: process 0's address (default: from the cluster environment)")
    r.add_argument("--num-processes", type=int, default=None, help="with --distributed")
    r.add_argument("--process-id", type=int, default=None, help="with --distributed")


def resume_command(args) -> str:
    """The exact command that continues an interrupted ``run``."""
    import shlex

    parts = ["mocomp", args.command, args.config, "--out", args.out, "--resume"]
    for item in args.set:
        parts += ["--set", item]
    if args.devices is not None:
        parts += ["--devices", str(args.devices)]
    return " ".join(shlex.quote(p) for p in parts)


def build_parser() -> argparse.ArgumentParser:
    from mocomp.models.predictors import PREDICTORS

    ap = argparse.ArgumentParser(prog="mocomp", description=(
        "Monte Carlo studies of motion-compensation predictors (Yuen et al. 2009; "
        "Schweikard et al. 2000)."))
    sub = ap.add_subparsers(dest="command", required=True)
    for command in ("run", "tune"):
        r = sub.add_parser(command, help=(
            "run the study of a TOML config (its kind = ...: `mocomp list`); writes <out>/<name>.*"
            if command == "run" else "the same as run (tuning studies are studies too)"))
        _run_arguments(r)
        r.set_defaults(func=_cmd_run)
    rp = sub.add_parser("reproduce", help="run the papers' checkable claims at a CPU size; writes "
                                          "<out>/claims.csv (paper value, ours, tolerance, verdict, kind)")
    rp.add_argument("--out", default="results", help="folder of claims.csv (default: results)")
    rp.add_argument("--work", default="runs/reproduce", help="folder of the studies' runs (resumable)")
    rp.add_argument("--only", nargs="*", default=[], help="claim ids or sources (fig9a, servo, ...); the other rows of an existing "
                                                            "claims.csv are kept")
    rp.add_argument("--readme", nargs="?", const="README.md", default=None,
                    help="also regenerate the claims table of README.md (between its markers)")
    rp.set_defaults(func=_cmd_reproduce)
    ls = sub.add_parser("list", help="the registered studies and the predictors, one line each")
    ls.set_defaults(func=_cmd_list)
    v = sub.add_parser("validate-rr", help="HRV statistics of RR records beside the synthetic generator")
    v.add_argument("folder", help="folder (or file) of RR/NN interval records")
    v.add_argument("--format", default="auto", choices=["auto", "text", "nsrdb_nn", "nsr2db_rr", "wfdb"])
    v.add_argument("--out", default="results")
    v.add_argument("--name", default="rr_validation", help="output file stem")
    v.set_defaults(func=_cmd_validate_rr)
    k = sub.add_parser("correlate", help="run a respiratory correlation model on a paired recording")
    k.add_argument("internal", help="internal trace (IntERAct text, or one CSV with t, ext_*, int_*)")
    k.add_argument("external", nargs="?", default=None,
                   help="external trace (IntERAct <name>_resp.txt; default: beside INTERNAL)")
    k.add_argument("--model", default=None,
                   help="deformation (the paper's), deformation_segment, linear, quadratic, dual_linear, "
                        "lagged, ... (default: the recommendation of results/resp_correlation.json, "
                        "else linear)")
    k.add_argument("--xray-every", type=float, default=None,
                   help="seconds between X-ray snapshots (default: the protocol of "
                        "results/resp_correlation.json's recommendation, else 10)")
    k.add_argument("--fifo", type=int, default=None,
                   help="snapshots kept in the model (default: the recommended FIFO of "
                        "results/resp_correlation.json for the recommended model, the best-ranked "
                        "one there for another, else 10)")
    k.add_argument("--init-xrays", type=int, default=None,
                   help="X-rays of an initialisation stage before treatment (beam off until it ends; "
                        "0: none, X-rays every --xray-every from the start; default: the protocol of "
                        "results/resp_correlation.json's recommendation, else 0)")
    k.add_argument("--init-interval", type=float, default=None,
                   help="their spacing (s; default: that protocol's, else 1.5)")
    k.add_argument("--delta", type=float, default=None, help="patient-motion threshold (mm); off if absent")
    k.add_argument("--vel-window", type=float, default=0.4, help="velocity window for dual models (s)")
    k.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    _max_missing_argument(k)
    k.add_argument("--out", required=True,
                   help="CSV of the per-sample series (t, signals, predictions, err_mm, beam, snapshot, "
                        "n_snapshots, measured); the summary goes beside it as JSON (o.csv -> o.json)")
    k.set_defaults(func=_cmd_correlate)
    c = sub.add_parser("mci-characterize", help="fit the MCI's PID and measure its closed loop in MJX")
    c.add_argument("--out", default="results")
    c.add_argument("--seed", type=int, default=0)
    c.set_defaults(func=_cmd_mci)
    b = sub.add_parser("bench", help="benchmarks (BENCHMARKS.md): predictors (trace-steps/s), compare "
                                     "(EKF vs NumPy loop vs dynamax), mjx (MCI, servo, arm steps/s), "
                                     "fused (the fused EKF kernel's compile per variant), startup (JAX's start-up "
                                     "per GPU allocator), trace (the arm's tracing, MJX's step jitted or bare), "
                                     "suite (all GPU rows)")
    b.add_argument("suite", choices=sorted(BENCH_SUITES))
    b.add_argument("args", nargs=argparse.REMAINDER, help="options of the suite (--help for them)")
    b.set_defaults(func=_cmd_bench)
    p = sub.add_parser("plot", help="redraw the plots of a finished result set (any study)")
    p.add_argument("result", help="any file of the result set: <name>.csv, <name>.json, ...")
    p.add_argument("--out", default=None, help="folder for the PNGs (default: beside the result)")
    p.set_defaults(func=_cmd_plot)
    q = sub.add_parser("predict", help="run one predictor over a recorded trace CSV (columns t, z)")
    q.add_argument("trace", help="CSV with a header t,z (t in s on a uniform clock, z in mm)")
    q.add_argument("--predictor", required=True, choices=sorted(PREDICTORS))
    q.add_argument("--horizon", type=int, default=1, help="samples ahead (default 1)")
    q.add_argument("--out", required=True, help="CSV: the trace's rows and their prediction")
    q.add_argument("--init-s", type=float, default=30.0, help="seconds used to initialise (default 30)")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a predictor parameter, e.g. --set sigma_r=1.3")
    q.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    _max_missing_argument(q)
    q.set_defaults(func=_cmd_predict)
    return ap


def main(argv: list[str] | None = None) -> int:
    from mocomp.mocap.io import TraceFileError

    from .config import ConfigError

    args = build_parser().parse_args(argv)
    from .xla_flags import CLI_MIN_COMPILE_S, configure_compile_cache

    configure_compile_cache(min_compile_s=CLI_MIN_COMPILE_S)
    try:
        return args.func(args)
    except (ConfigError, TraceFileError) as e:
        print(f"mocomp: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if getattr(args, "func", None) is _cmd_run:
            print(f"mocomp: interrupted; finished pieces are kept. Continue with: "
                  f"{resume_command(args)}", file=sys.stderr)
        else:
            print("mocomp: interrupted", file=sys.stderr)
        return 130


_PYTHON_SHOWWARNING = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """mocomp's notices about its inputs (``TraceWarning``: samples dropped, trimmed or resampled)
    as one line, ``mocomp: warning: ...``; any other warning as Python shows it."""
    from mocomp.mocap.io import TraceWarning

    if issubclass(category, TraceWarning):
        print(f"mocomp: warning: {message}", file=sys.stderr if file is None else file)
    else:
        _PYTHON_SHOWWARNING(message, category, filename, lineno, file, line)


def console() -> int:
    """The ``mocomp`` command: ``main`` with mocomp's own notices shown without a source path."""
    warnings.showwarning = _show_warning
    return main()


if __name__ == "__main__":
    sys.exit(console())
