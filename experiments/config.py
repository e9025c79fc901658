"""The config tables the cardiac studies share: motion, sensor, evaluation, the sweep axis and
the ``[predictors.<name>]`` tables (whose options are the predictor classes' own specs,
``models.predictors.option_specs``).  Parsing, overrides and validation of whole configs are
``experiments.schema`` and ``experiments.runner``; ``conditions`` / ``set_path`` expand a sweep
axis, ``validate_study`` holds the cross-field checks of a cardiac evaluation.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocomp.models.predictors import PREDICTORS, make_predictor, option_specs

from .schema import ConfigError, check_value, coerce, field_choices, field_range  # noqa: F401


@dataclass(frozen=True)
class MotionConfig:
    """Target motion: the cycle template warped by heart rate (Yuen et al. Sections 2, 4.2, 5.4)."""

    source: str = field(default="template", metadata=field_choices(
        "template", "cycle_csv", "trace_csv",
        doc="template: built-in; cycle_csv: one recorded cycle (t, position); trace_csv: a whole trace"))
    csv: str = field(default="", metadata={"doc": "path of the CSV for cycle_csv / trace_csv", "path": True})
    template: str = field(default="default", metadata=field_choices(
        "default", "nyquist9",
        doc="built-in template (source = template): default (12 harmonics) or nyquist9 (9 harmonics)"))
    bpm: float = field(default=60.0, metadata=field_range(20.0, 240.0, doc="heart rate (bpm)"))
    delta_bpm: float = field(default=0.0, metadata=field_range(-60.0, 60.0, doc="step change of rate (bpm)"))
    step_time_s: float = field(default=30.0, metadata=field_range(0.0, 1e5, doc="time of the step (s)"))
    sigma_hr_bpm: float = field(default=0.0, metadata=field_range(0.0, 30.0, doc="beat-to-beat rate std (bpm)"))
    amplitude_scale: float = field(default=1.0, metadata=field_range(0.0, 10.0, False, True))
    random_phase: bool = field(default=True, metadata={"doc": "random cardiac phase at t = 0"})


@dataclass(frozen=True)
class SensorConfig:
    rate_hz: float = field(default=28.0, metadata=field_range(1.0, 10000.0, doc="frame rate (Hz)"))
    sigma_mm: float = field(default=1.3, metadata=field_range(0.0, 50.0, doc="noise std sigma_R (mm)"))
    delay_ms: float = field(default=0.0, metadata=field_range(0.0, 5000.0, doc="measurement latency (ms)"))


@dataclass(frozen=True)
class EvalConfig:
    init_s: float = field(default=30.0, metadata=field_range(0.0, 1e5, False, True, doc="data to initialise (s)"))
    eval_s: float = field(default=10.0, metadata=field_range(0.0, 1e5, False, True, doc="evaluated span (s)"))
    horizon: int = field(default=1, metadata=field_range(1, 10000, doc="prediction horizon beyond the delay (samples)"))
    trials: int = field(default=100, metadata=field_range(1, 10_000_000, doc="Monte Carlo trials per point"))
    chunk: int = field(default=1000, metadata=field_range(1, 10_000_000, doc="trials computed at once"))


@dataclass(frozen=True)
class SweepConfig:
    param: str = field(default="sensor.sigma_mm", metadata={"doc": "dotted key path to vary"})
    values: tuple[float, ...] = field(default=(1.3,), metadata={"doc": "values of the swept key"})
    pack: bool = field(default=False, metadata={
        "doc": "compute conditions that share their predictor programs in one call per predictor, up to "
               "eval.chunk traces (fewer, larger calls for GPUs; results equal to float rounding)"})


@dataclass(frozen=True)
class PredictorConfig:
    name: str
    static: tuple[tuple[str, Any], ...] = ()
    params: tuple[tuple[str, float], ...] = ()


_SECTIONS = {"motion": MotionConfig, "sensor": SensorConfig, "eval": EvalConfig}  # sweepable tables


def parse_predictors(preds: Any) -> tuple[PredictorConfig, ...]:
    """The ``[predictors.<name>]`` tables of a config, in order; at least one."""
    if not isinstance(preds, dict) or not preds:
        raise ConfigError("predictors must hold at least one predictor table, e.g. [predictors.ekf]")
    return tuple(parse_predictor(n, d) for n, d in preds.items())


def parse_predictor(name: str, data: Any) -> PredictorConfig:
    path = f"predictors.{name}"
    if name not in PREDICTORS:
        raise ConfigError(f"predictors: unknown predictor {name!r}; choose from {sorted(PREDICTORS)}")
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must be a table of options, got {data!r}")
    specs = option_specs(name)
    static, params = {}, {}
    for key, value in data.items():
        kp = f"{path}.{key}"
        spec = specs.get(key)
        if spec is None:
            raise ConfigError(f"{path}: unknown key {key!r}; allowed keys {sorted(specs)}")
        if spec.kind == "flag":                  # a model flag, or a run flag (fused: the backend)
            static[key] = coerce(kp, value, bool)
            continue
        value = coerce(kp, value, int if spec.kind == "static" else float)
        check_value(kp, value, {"range": spec.range})
        (static if spec.kind == "static" else params)[key] = value
    try:  # the model's own cross-option checks (e.g. relock_window <= n_init; fused with re-locking)
        make_predictor(name, 1.0, **static)
    except (ValueError, KeyError) as e:
        raise ConfigError(f"{path}: {e.args[0] if e.args else e}") from None
    return PredictorConfig(name=name, static=tuple(sorted(static.items())),
                           params=tuple(sorted(params.items())))


# ---- the sweep axis: a dotted key path into the config -------------------------------------

def set_path(cfg, path: str, value) :
    """A copy of ``cfg`` with the key at dotted ``path`` set to ``value`` (validated)."""
    parts = path.split(".")
    if parts[0] == "predictors":
        if len(parts) != 3:
            raise ConfigError(f"sweep.param = {path!r}: use predictors.<name>.<key>")
        _, pname, key = parts
        names = [p.name for p in cfg.predictors]
        if pname not in names:
            raise ConfigError(f"sweep.param = {path!r}: predictor {pname!r} is not in this study ({names})")
        spec = option_specs(pname).get(key)
        if spec is not None and spec.kind == "static" and isinstance(value, float) and value.is_integer():
            value = int(value)
        out = []
        for p in cfg.predictors:
            if p.name == pname:
                merged = {**dict(p.static), **dict(p.params), key: value}
                p = parse_predictor(pname, merged)
            out.append(p)
        return dataclasses.replace(cfg, predictors=tuple(out))
    if len(parts) != 2 or parts[0] not in _SECTIONS:
        raise ConfigError(f"sweep.param = {path!r}: use <section>.<key> with section in "
                          f"{sorted(_SECTIONS)} or predictors.<name>.<key>")
    section, key = parts
    cls = _SECTIONS[section]
    fmap = {f.name: f for f in dataclasses.fields(cls)}
    if key not in fmap or typing.get_type_hints(cls)[key] not in (float, int):
        numeric = [n for n in fmap if typing.get_type_hints(cls)[n] in (float, int)]
        raise ConfigError(f"sweep.param = {path!r}: {section} has no numeric key {key!r}; "
                          f"numeric keys {numeric}")
    typ = typing.get_type_hints(cls)[key]
    if typ is int:
        if float(value) != int(value):
            raise ConfigError(f"sweep.values: {path} needs integers, got {value!r}")
        value = int(value)
    check_value(path, value, dict(fmap[key].metadata))
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **{key: value})})


def conditions(cfg) -> list:
    """The study's conditions: one config per value of the sweep axis."""
    return [set_path(cfg, cfg.sweep.param, v) for v in cfg.sweep.values]


def validate_study(cfg) -> None:
    """Cross-field checks, run on every condition of the sweep."""
    if not cfg.sweep.values:
        raise ConfigError("sweep.values is empty; give at least one value")
    twice = sorted({v for v in cfg.sweep.values if list(cfg.sweep.values).count(v) > 1})
    if twice:
        raise ConfigError(f"sweep.values holds {twice} more than once; each value is one condition "
                          "(more trials: eval.trials)")
    m = cfg.motion
    if m.source == "template" and m.csv:
        raise ConfigError(f"motion.csv = {m.csv!r} would be ignored: it is read only when "
                          "motion.source is 'cycle_csv' or 'trace_csv' (set one, or drop motion.csv)")
    if m.source != "template":
        if not m.csv:
            raise ConfigError(f"motion.csv must name a file when motion.source = {m.source!r}")
        if not Path(m.csv).is_file():
            what = "is a folder" if Path(m.csv).is_dir() else "does not exist"
            raise ConfigError(f"motion.csv = {m.csv!r} {what}; motion.source = {m.source!r} needs a "
                              "CSV file with columns t, position")
    for c in conditions(cfg):
        after = c.motion.bpm + c.motion.delta_bpm
        if not 20.0 <= after <= 240.0:
            raise ConfigError(
                f"motion.delta_bpm = {c.motion.delta_bpm!r} takes the heart rate to {after:g} bpm; "
                f"allowed motion.bpm + motion.delta_bpm in [20, 240] "
                f"(delta_bpm in [{20.0 - c.motion.bpm:g}, {240.0 - c.motion.bpm:g}])")
        fs = c.sensor.rate_hz
        n_total = int(math.floor((c.eval.init_s + c.eval.eval_s) * fs + 1e-9))
        n_init = int(math.floor(c.eval.init_s * fs + 1e-9))
        if n_total - n_init < 1:
            raise ConfigError(f"eval.eval_s = {c.eval.eval_s} holds no sample at {fs} Hz")
        if c.sensor.delay_ms * 1e-3 >= c.eval.init_s:
            raise ConfigError(f"sensor.delay_ms = {c.sensor.delay_ms} is longer than the initialisation "
                              f"span eval.init_s = {c.eval.init_s} s; allowed delay_ms < "
                              f"{c.eval.init_s * 1e3:g}")
        start = n_init - c.total_horizon + 1
        fastest = c.motion.bpm + max(0.0, c.motion.delta_bpm) + 4 * c.motion.sigma_hr_bpm
        for p in c.predictors:
            from mocomp.models.predictors import make_predictor

            pred = make_predictor(p.name, fs, **dict(p.static))
            need = pred.min_history()
            if start < need:
                raise ConfigError(
                    f"eval.init_s = {c.eval.init_s}: {p.name} needs {need} samples of history "
                    f"(plus horizon {c.total_horizon} - 1), only {n_init} at {fs} Hz; allowed init_s >= "
                    f"{(need + c.total_horizon - 1) / fs:.3f}")
            m = getattr(pred, "harmonics", None)
            if m is not None and m * fastest / 60.0 >= fs / 2:
                raise ConfigError(
                    f"predictors.{p.name}.harmonics = {m}: harmonic {m} of {fastest:.1f} bpm "
                    f"({m * fastest / 60:.2f} Hz) is above the Nyquist rate {fs / 2:.2f} Hz; allowed "
                    f"harmonics <= {max(1, math.ceil(fs / 2 * 60 / fastest) - 1)}")


def dump_predictors(preds) -> dict:
    """``[predictors.<name>]`` tables as a config file holds them (the canonical form)."""
    return {p.name: {**dict(p.static), **dict(p.params)} for p in preds}


def predictor_table(default=None) -> dict:
    """Field metadata of a ``[predictors.<name>]`` table for ``experiments.schema``: parsed by
    ``parse_predictors``; ``default`` (a raw table) when the config has none (all five
    predictors with their defaults if None)."""
    raw = default if default is not None else {name: {} for name in PREDICTORS}
    return {"parse": lambda data, path: parse_predictors(data), "dump": dump_predictors,
            "default_raw": raw, "doc": "predictor tables [predictors.<name>] with their options"}
