"""The Fig. 9A ablation (experiments/fig9a_ablation.py) at a tiny size: rows for every filter of
the chosen templates, the truncated templates are the default's first harmonics, and the CSV is
written whole."""
import numpy as np
import pandas as pd

from mocomp.experiments import fig9a_ablation as fa
from mocomp.mocap.template import named_template


def test_templates_of_the_ablation():
    full, nine = named_template("default"), named_template("nyquist9")
    assert fa.TEMPLATES["default_cut9"] == ("default", 9) and full.amp.shape[0] == 12
    assert nine.amp.shape[0] == 9 and not np.allclose(np.asarray(nine.amp), np.asarray(full.amp[:9]))


def test_tiny_run_rows_and_csv(tmp_path, monkeypatch):
    rows = fa.run(trials=3, templates=("default_cut8",), variants=("paper",))
    assert [(r[0], r[1], r[2], r[3]) for r in rows] == [
        ("default_cut8", 8, "paper", p) for p in ("last_cycle", "ar", "fading_ar", "wflc", "ekf")]
    assert all(np.isfinite(r[4]) and r[4] > 0 and r[6] == 3 for r in rows)
    monkeypatch.setattr(fa, "run", lambda trials: rows)
    fa.main(["--trials", "3", "--out", str(tmp_path)])
    df = pd.read_csv(tmp_path / "fig9a_ablation.csv")
    assert list(df.columns) == ["template", "template_harmonics", "variant", "predictor", "rmse_mean_mm",
                                "rmse_sem_mm", "n", "sigma_mm"] and len(df) == 5
