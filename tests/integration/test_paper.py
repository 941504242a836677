"""A short run of the paper's Sect. 5.1 experiment through its command line."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path


def test_short_paper_run_prints_sane_json_and_plots(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "wmmd.paper", "--json", "--samples", "900", "--plots",
         str(tmp_path)],
        capture_output=True, text=True, timeout=120, check=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    result = json.loads(out.stdout)
    for key in ("rules", "train_rmse", "valid_rmse", "valid_nrmse", "tracking_rms_rad"):
        assert key in result
    assert result["samples"] == {"total": 900, "train": 750, "period_s": 0.02}
    assert 1 <= result["rules"] <= 64
    assert all(math.isfinite(result[k]) for k in ("train_rmse", "valid_rmse", "valid_nrmse"))
    assert 0.0 < result["valid_nrmse"] < 0.5
    tracking = result["tracking_rms_rad"]
    assert 0.0 < tracking["fnn_ekf"] < 0.5 * tracking["pd"]
    assert result["fnn_stats"]["rejected"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig5_rules.png", "fig6_trained.png", "fig7_predicted.png",
        "fig8_prediction_error.png", "fig9_uncertainty.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in tmp_path.iterdir())


def test_bad_sample_count_is_refused() -> None:
    out = subprocess.run([sys.executable, "-m", "wmmd.paper", "--samples", "10"],
                         check=False, capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 2
    assert out.stderr.endswith("error: argument --samples: 10 must be >= 60\n")


def test_compare_prints_its_table_without_json() -> None:
    out = subprocess.run([sys.executable, "-m", "wmmd.cli", "paper", "--compare", "--samples",
                          "600"], capture_output=True, text=True, timeout=300, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    lines = out.stdout.splitlines()
    assert any(line.startswith("compare: the same stream (600 samples, 500 train)")
               for line in lines)
    for method in ("EKF pair", "weight KF alone", "gradient (η_w"):
        rows = [line for line in lines if line.strip().startswith(method)]
        assert len(rows) == 2, method  # its table row and its learning curve
