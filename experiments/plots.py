"""Plots in the style of Yuen et al. (2009) Fig. 9: RMSE against the swept condition."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from .config import ConfigError  # noqa: E402
from .study import ResultFiles  # noqa: E402

LABELS = {"last_cycle": "Last cycle", "wflc": "WFLC", "ar": "AR filter",
          "fading_ar": "Fading AR filter", "ekf": "EKF"}
AXIS = {"sensor.sigma_mm": r"Measurement noise $\sigma_R$ (mm)",
        "motion.delta_bpm": r"Heart rate change $\Delta$HR (bpm)",
        "motion.sigma_hr_bpm": r"Beat-to-beat heart-rate std $\sigma_{HR}$ (bpm)",
        "sensor.delay_ms": "Measurement delay (ms)"}
STYLE = {"last_cycle": ("tab:gray", "s"), "wflc": ("tab:green", "^"), "ar": ("tab:blue", "o"),
         "fading_ar": ("tab:orange", "v"), "ekf": ("tab:red", "D")}


def plot_sweep(table: pd.DataFrame, out: str | Path, title: str = "") -> Path:
    """RMSE (mean, band = +-1 std over trials) per predictor against the swept value.

    The dashed line is the measurement noise sigma_R: a predictor below it predicts better than
    the raw measurement itself.
    """
    out = Path(out)
    param = str(table["param"].iloc[0])
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, g in table.groupby("predictor", sort=False):
        g = g.sort_values("value")
        color, marker = STYLE.get(name, (None, "o"))
        x, m, s = g["value"].to_numpy(), g["rmse_mean_mm"].to_numpy(), g["rmse_std_mm"].to_numpy()
        ax.plot(x, m, marker=marker, color=color, label=LABELS.get(name, name), ms=4)
        ax.fill_between(x, m - s, m + s, color=color, alpha=0.15, lw=0)
    g0 = table.drop_duplicates("value").sort_values("value")
    ax.plot(g0["value"], g0["sigma_mm"], "k--", lw=1, label=r"$\sigma_R$")
    ax.set_xlabel(AXIS.get(param, param))
    horizon = int(table["horizon"].iloc[0])
    ax.set_ylabel(f"RMSE of {horizon}-sample-ahead prediction (mm)")
    n = int(table["n"].max())
    ax.set_title(f"{title or table['study'].iloc[0]}\n{n} trials per point; band: ±1 s.d. over trials", fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return save_figure(fig, out)


def warm_up() -> None:
    """Pay, once per process, what the first plot costs besides its own drawing: matplotlib's
    Agg canvas, the font list (built on a machine's first use), the default font's glyphs, the
    mathtext parser and the PNG writer, by drawing a tiny figure of the same elements as
    ``plot_sweep`` into memory.  The run skeleton calls it in a thread after a study's first piece
    (``runner.PlotWarmUp``), so that the result set's plots are not the process's first."""
    import io

    fig, ax = plt.subplots(figsize=(1.0, 1.0))
    ax.plot([0.0, 1.0], [0.0, 1.0], marker="o", ms=2, label=r"$\sigma_R$ (mm)")
    ax.fill_between([0.0, 1.0], [0.0, 0.0], [1.0, 1.0], alpha=0.15, lw=0)
    ax.set_title("RMSE\n±1 s.d.", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=20)
    plt.close(fig)


def save_figure(fig, out: str | Path, dpi: int = 120) -> Path:
    """Save ``fig`` to ``out`` through a temporary file (never a half-written PNG); close it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.png")
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    tmp.replace(out)
    return out


def plot_result_csv(csv_path: str | Path, out: str | Path | None = None) -> Path:
    csv_path = Path(csv_path)
    table = pd.read_csv(csv_path)
    missing = {"predictor", "param", "value", "rmse_mean_mm", "rmse_std_mm", "sigma_mm"} - set(table)
    if missing:
        raise ValueError(f"{csv_path}: not a mocomp sweep result (missing columns {sorted(missing)})")
    if not np.isfinite(table["rmse_mean_mm"]).any():
        raise ValueError(f"{csv_path}: no finite RMSE to plot")
    return plot_sweep(table, out or csv_path.with_suffix(".png"))


@dataclass(frozen=True)
class _ReadFiles(ResultFiles):
    """ResultFiles that remember the paths a plot asked for (to name them when it fails)."""

    asked: list = field(default_factory=list)

    def path(self, suffix: str, ext: str) -> Path:
        p = super().path(suffix, ext)
        if p not in self.asked:
            self.asked.append(p)
        return p


def plot_result_set(result: str | Path, out: str | Path | None = None) -> list[Path]:
    """``mocomp plot``: redraw the plots of a finished result set from any of its files.

    Refused with a ConfigError naming the file: an ``out`` (default: the result's folder) that is
    not a writable folder, a file of the set that the study's plots read and is missing, and
    files they cannot read (not CSV, columns missing: damaged, or not what the JSON's kind says).
    A plot that fails on files whose bytes are those the run recorded (the JSON's ``outputs``)
    is a fault of the plot and raises as it is.
    """
    from .outputs import check_out_dir
    from .runner import result_files

    study, files = result_files(result, out)
    check_out_dir(files.out or files.folder)
    files = _ReadFiles(files.folder, files.name, files.out)
    try:
        return study.plot(files)
    except FileNotFoundError as e:
        raise ConfigError(f"{e.filename}: missing from the result set {files.name!r} of {str(files.folder)!r} "
                          f"(its {study.kind!r} plots read it); rerun the study") from None
    except (KeyError, IndexError, TypeError, ValueError) as e:
        changed = _changed_since_the_run(files)
        if changed == []:
            raise  # every file as the run wrote it: a fault of the plot, not of its input
        read = ", ".join(str(p) for p in (changed or [p for p in files.asked if p.is_file()]))
        what = f"no column or key {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
        since = " (changed since the run wrote it)" if changed else ""
        raise ConfigError(f"{read}: not a readable {study.kind!r} result{since} ({what}); "
                          f"rerun the study") from None


def _changed_since_the_run(files: _ReadFiles) -> list[Path] | None:
    """The files a plot read whose bytes differ from the digests the run recorded in the set's
    JSON (``outputs``); None when the JSON records none (results of older runs)."""
    import json

    from .checkpoint import file_digest

    try:
        recorded = json.loads((files.folder / f"{files.name}.json").read_text()).get("outputs")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(recorded, dict):
        return None
    asked = [p for p in files.asked if p.suffix != ".png" and p.name != f"{files.name}.json"]
    return [p for p in asked if not p.is_file() or recorded.get(p.name) != file_digest(p)]
