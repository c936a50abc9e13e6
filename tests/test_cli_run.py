"""The README's dry run, end to end through the CLI (on a simulated clock to keep it quick)."""
import json
import subprocess
import sys


def test_dry_run_converges_with_exit_0(tmp_path):
    summary = tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--sim-time", "--no-status",
                           "--log-dir", str(tmp_path), "--summary-json", str(summary)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert s["converged"] and s["final_t3_px"] <= 2.0
    assert s["overruns"] == 0 and s["stop_confirmed"] is True
    assert "outcome        converged" in proc.stderr


def test_lab_config_dry_run_with_rendered_images_converges(tmp_path):
    summary = tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--config", "config/dual_ur5.yaml",
                           "--driver", "sim", "--sim-time", "--quiet", "--log-dir", str(tmp_path),
                           "--summary-json", str(summary)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert s["converged"] and s["final_t3_px"] <= 2.0


def test_time_limit_exit_3(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--sim-time", "--quiet",
                           "--log-dir", str(tmp_path), "--max-seconds", "3"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3
