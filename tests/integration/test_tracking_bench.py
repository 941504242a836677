"""The tracking bench in its quick form: FNN-EKF beats PD + gravity on the open-door task."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_quick_bench_fnn_ekf_beats_pd_gravity(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "wmmd.cli", "bench", "tracking", "--quick", "--json",
         "--controllers", "pd_gravity,fnn_ekf", "--plots", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["task"] == "open_door_quick" and report["laps"] == 1
    pdg, fnn = report["controllers"]["pd_gravity"], report["controllers"]["fnn_ekf"]
    for r in (pdg, fnn):
        for key in ("arm_joint_rms_rad", "arm_joint_max_rad", "base_pos_rms_m",
                    "flange_pos_rms_m"):
            assert len(r[key]) == 1 and r[key][0] > 0.0, key
    assert fnn["arm_joint_rms_rad"][0] < pdg["arm_joint_rms_rad"][0]
    assert fnn["base_pos_rms_m"][0] < pdg["base_pos_rms_m"][0]
    assert 1 <= fnn["rules"] <= 64
    assert pdg["rules"] == 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "fnn_ekf_platform.png" in pngs and "fnn_ekf_arm_6.png" in pngs
    assert len(pngs) == 14  # platform + six joints, for each of the two controllers
