"""Plots of the respiratory study (``experiments.resp_study``)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

LABELS = {"deformation": "Deformation model\n(Schweikard 2000)", "deformation_segment": "Deformation,\nper segment",
          "linear": "Linear", "quadratic": "Quadratic", "dual_linear": "Dual linear",
          "dual_quadratic": "Dual quadratic", "gating": "Gating", "none": "No compensation"}


def _short(name: str) -> str:
    """Tick label: 'extmarker_<session>_<m>_from_<in>' -> 'EM <hhmm> <m>'; IntERAct names cut."""
    parts = name.split("_")
    if parts[0] == "extmarker" and len(parts) >= 5:
        return f"EM {parts[1][-4:]} {parts[2]}"
    return parts[0] + ("_" + parts[-1] if len(parts) > 1 else "")


def _save(fig, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(out)
    return out


def plot_synthetic(table: pd.DataFrame, per_patient: dict, out: str | Path, title: str = "") -> Path:
    """Left: beam-on RMSE per method (box over patients).  Right: beam-on fraction."""
    out = Path(out)
    methods = list(table["method"])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.4), gridspec_kw={"width_ratios": [2, 1]})
    data = [np.asarray(per_patient[m]["rmse_mm"])[np.isfinite(per_patient[m]["rmse_mm"])] for m in methods]
    a1.boxplot(data, showfliers=False)
    a1.set_xticks(range(1, len(methods) + 1), [LABELS.get(m, m) for m in methods], fontsize=7)
    a1.set_ylabel("RMSE of target prediction, beam on (mm)")
    a1.grid(alpha=0.3, axis="y")
    a2.bar(range(len(methods)), table["beam_on_fraction"], color="tab:blue")
    a2.set_xticks(range(len(methods)), [LABELS.get(m, m) for m in methods], fontsize=6, rotation=60)
    a2.set_ylabel("beam-on fraction")
    a2.set_ylim(0, 1.05)
    a2.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{title}\n{int(table['n'].max())} synthetic patients; boxes: quartiles, whiskers 1.5 IQR",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, out)


def plot_real(table: pd.DataFrame, traces: dict, out: str | Path, title: str = "") -> Path:
    """Left: beam-on RMSE per trace and method.  Right: SI of the first trace, truth and models."""
    out = Path(out)
    pivot = table.pivot(index="trace", columns="method", values="rmse_mm")
    methods = [m for m in dict.fromkeys(table["method"])]
    pivot = pivot[methods]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [3, 2]})
    x = np.arange(len(pivot.index))
    w = 0.8 / len(methods)
    for j, m in enumerate(methods):
        a1.bar(x + (j - len(methods) / 2 + 0.5) * w, pivot[m].to_numpy(), w, label=LABELS.get(m, m).replace("\n", " "))
    a1.set_xticks(x, [_short(str(i)) for i in pivot.index], fontsize=6, rotation=45, ha="right")
    a1.set_ylabel("RMSE, beam on (mm)")
    top = np.nanpercentile(pivot.to_numpy(), 90) * 1.5
    a1.set_ylim(0, top if np.isfinite(top) and top > 0 else None)
    a1.legend(fontsize=6, ncol=2)
    a1.grid(alpha=0.3, axis="y")
    name = next(iter(traces))
    tr = traces[name]
    y = tr["y"]
    dt = float(np.median(np.diff(tr["t"])))
    n = min(len(y), int(90 / dt))
    tt = np.arange(n) * dt
    a2.plot(tt, y[:n, 1], "k", lw=1.5, label="internal SI (measured)")
    for m, c in (("deformation", "tab:red"), ("linear", "tab:blue"), ("gating", "tab:green")):
        if m in tr:
            p = tr[m][:n, 1].copy()
            p[~tr[m + "_beam"][:n].astype(bool)] = np.nan
            a2.plot(tt, p, color=c, lw=1, label=f"{LABELS.get(m, m).splitlines()[0]} (beam on)")
    a2.set_xlabel("time since treatment start (s)")
    a2.set_ylabel("SI (mm)")
    a2.set_title(name, fontsize=8)
    a2.legend(fontsize=6)
    a2.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, out)
