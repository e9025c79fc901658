"""What the MCI adds in Section 6 depends on how the 28 Hz predictions reach the 1 kHz loop.

Yuen et al. (2009) report a mean 0.14 mm RMSE added by the MCI following the EKF trajectory
(Section 6; 1.15 / 1.23 / 1.28 mm synchronisation against 1.01 / 1.08 / 1.22 mm prediction).  The
paper says the 82 ms-ahead predictions "were sent to the 1 kHz PID control loop"; how the loop
fills the 35.7 ms between two predictions is not stated (Section 4.1.1 names Whittaker-Shannon
interpolation as the way to reach the control rate).  This ablation runs the servo study
(configs/servo_3dus.toml: the fitted tracker error model, the quantised MCI) with the EKF and three
command paths (``models.interp``):

* ``lanczos``: W-S interpolation, Lanczos window (mocomp's default);
* ``hold``: each 28 Hz prediction held until the next (on average half a sample, 18 ms, late);
* ``hold_centred``: the nearest prediction held (the same staircase, no lag).

Nothing is fitted here; the added error is mci_rmse - pred_rmse as in the paper (both from the
same run).  Writes ``<out>/servo_command_ablation.csv`` and ``.md``.  Run:
``python -m mocomp.experiments.servo_command_ablation [--trials 10] [--out results]``.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

WINDOWS = ("lanczos", "hold", "hold_centred")
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "servo_3dus.toml"
COLUMNS = ["window", "sigma_mm", "pred_rmse_mm", "command_rmse_mm", "mci_rmse_mm", "added_by_mci_mm",
           "added_by_mci_std_mm", "n"]


def run(trials: int = 10, work: Path | None = None, log=None):
    import pandas as pd

    from . import runner

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(work or tmp)
        for w in WINDOWS:
            overrides = (f"eval.trials={trials}", "contact.enabled=false", "predictors={ekf={harmonics=8}}",
                         f'interp.window="{w}"', "baseline.uncompensated_delay_ms=[75.0]",
                         f"name=servo_{w}")
            _, res = runner.run_study(CONFIG, base / w, overrides=overrides, log=log or (lambda s: None))
            t = pd.read_csv(base / w / f"servo_{w}.csv")
            t = t[(t.condition == "compensated") & (t.predictor == "ekf")]
            for r in t.itertuples():
                rows.append({"window": w, "sigma_mm": r.sigma_mm, "pred_rmse_mm": r.pred_rmse_mm,
                             "command_rmse_mm": r.command_rmse_mm, "mci_rmse_mm": r.mci_rmse_mm,
                             "added_by_mci_mm": r.added_by_mci_mm, "added_by_mci_std_mm": r.added_by_mci_std_mm,
                             "n": r.n})
    return pd.DataFrame(rows, columns=COLUMNS)


def markdown(df, trials: int) -> str:
    from .servo_pipeline import PAPER

    paper = PAPER["added_by_mci_mm"][1.30]  # Section 6, printed beside the result only
    lines = ["# Section 6: the error the MCI adds, by command path (ablation)", "",
             f"`python -m mocomp.experiments.servo_command_ablation --trials {trials} --out results` "
             "(configs/servo_3dus.toml, EKF, free space, seed 0; RMSE in mm, mean over trials; "
             f"paper: {paper} mm added at every σR).", "",
             "| command path | σR (mm) | prediction | MCI | added by the MCI |", "|---|---|---|---|---|"]
    for r in df.itertuples():
        lines.append(f"| {r.window} | {r.sigma_mm:.2f} | {r.pred_rmse_mm:.3f} | {r.mci_rmse_mm:.3f} | "
                     f"{r.added_by_mci_mm:+.3f} ± {r.added_by_mci_std_mm:.3f} |")
    mean = df.groupby("window", sort=False).added_by_mci_mm.mean()
    lines += ["", "Mean added error over the three noise levels: "
              + ", ".join(f"{w} {v:+.3f} mm" for w, v in mean.items()) + f" (paper +{paper}).", "",
              "With W-S interpolation the MCI (20.6 Hz, 14 ms, compensated by the 82 ms horizon) "
              "follows the command so closely that it adds a few hundredths of a mm; a plain hold adds the error of its "
              "half-sample lag; a centred hold's staircase is smoothed by the MCI, which then removes "
              "some of the prediction noise. The paper's value lies between these readings of an "
              "unstated detail, so it is not a prediction of this model."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    from .checkpoint import atomic_write

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--out", default="results")
    a = ap.parse_args(argv)
    if a.trials < 2:
        raise SystemExit("--trials must be >= 2")
    df = run(a.trials)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "servo_command_ablation.csv",
                 lambda p: df.to_csv(p, index=False, float_format="%.6g", lineterminator="\n"))
    atomic_write(out / "servo_command_ablation.md", lambda p: p.write_text(markdown(df, a.trials)))
    print(markdown(df, a.trials))


if __name__ == "__main__":
    main()
