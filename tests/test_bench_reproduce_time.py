"""bench/reproduce_time.py on two hand-made grids: the per-experiment sums, and --against, which
times the runs that recorded the same metrics (the same work) apart from the others."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def grid(root: Path, runs: dict) -> Path:
    """A runs directory: sweep.jsonl with one start and one end per run, and each run's metrics.json."""
    lines = [{"time": "2026-01-01T00:00:00+00:00", "event": "start", "run": k} for k in runs]
    for key, (wall_s, metrics) in runs.items():
        lines.append(
            {"time": "2026-01-01T00:10:00+00:00", "event": "end", "run": key, "status": "done", "wall_s": wall_s}
        )
        (root / key).mkdir(parents=True)
        (root / key / "metrics.json").write_text(json.dumps(metrics))
    lines.append({"time": "2026-01-01T00:10:00+00:00", "event": "sweep_end"})
    (root / "sweep.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return root


def metrics(mse: float, train_s: float) -> dict:
    return {
        "blind_mse": mse,
        "train": {"stages": {"field": {"final_loss": mse, "wall_s": train_s}}},
        "wall_time_s": {"train": train_s},
    }


def test_against_times_the_runs_with_the_same_metrics_apart(tmp_path):
    old = grid(
        tmp_path / "old",
        {
            "prediction/ballistic/neural_field/seed0": (100.0, metrics(1e-3, 90.0)),
            "prediction/ballistic/neural_field/seed1": (110.0, metrics(2e-3, 100.0)),
            "prediction/ballistic/vae_lstm/seed0": (300.0, metrics(3e-3, 280.0)),
        },
    )
    new = grid(
        tmp_path / "new",
        {
            "prediction/ballistic/neural_field/seed0": (120.0, metrics(1e-3, 110.0)),  # the same work, slower
            "prediction/ballistic/neural_field/seed1": (132.0, metrics(2e-3, 120.0)),
            "prediction/ballistic/vae_lstm/seed0": (150.0, metrics(3.1e-3, 140.0)),  # other arithmetic
        },
    )
    cmd = [sys.executable, str(ROOT / "bench" / "reproduce_time.py"), str(new), "--against", str(old)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["summed_run_s"] == 402.0 and out["per_experiment"]["prediction"]["runs"] == 3
    groups = out["against"]["groups"]
    assert groups["prediction/ballistic/neural_field"] == {
        "runs": 2,
        "run_s": 252.0,
        "against_s": 210.0,
        "same_results": 2,
        "ratio": 1.2,
    }
    assert groups["prediction/ballistic/vae_lstm"]["same_results"] == 0
    assert groups["prediction/ballistic/vae_lstm"]["ratio"] == 0.5
    same = out["against"]["runs_with_the_same_results"]
    assert (same["runs"], same["run_s"], same["against_s"], same["ratio"]) == (2, 252.0, 210.0, 1.2)


def test_a_grid_run_in_parts_sums_the_parts_and_counts_the_stopped_attempts(tmp_path):
    """A grid stopped once and run again: the sweep's wall time is the sum of the two parts' spans
    (not the first start to the last end, which holds the pause between them), and the stopped
    attempt's run time counts in the summed run time but not in the finished runs' phases."""
    a, b = "prediction/ballistic/neural_field/seed0", "prediction/ballistic/vae_lstm/seed0"

    def rec(t: str, **kw) -> dict:
        return {"time": f"2026-01-01T{t}+00:00", **kw}

    lines = [
        rec("00:00:00", event="sweep_start"),
        rec("00:00:01", event="start", run=a),
        rec("00:00:01", event="start", run=b),
        rec("00:01:41", event="end", run=a, status="done", wall_s=100.0),
        rec("00:03:21", event="end", run=b, status="interrupted", wall_s=200.0),
        rec("00:03:21", event="sweep_end", returncode=143),
        # a pause, then the same command again: the finished run is skipped
        rec("05:00:00", event="sweep_start"),
        rec("05:00:02", event="start", run=b),
        rec("05:02:32", event="end", run=b, status="done", wall_s=150.0),
        rec("05:02:40", event="sweep_end", returncode=0),
    ]
    (tmp_path / "sweep.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    for key, train_s in ((a, 90.0), (b, 140.0)):
        (tmp_path / key).mkdir(parents=True)
        (tmp_path / key / "metrics.json").write_text(json.dumps(metrics(1e-3, train_s)))
    cmd = [sys.executable, str(ROOT / "bench" / "reproduce_time.py"), str(tmp_path), "--wall-s", "300", "200"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert [(p["span_s"], p["runs_finished"], p["runs_stopped"]) for p in out["parts"]] == [
        (200.0, 1, 1),
        (158.0, 1, 0),
    ]
    assert out["sweep_wall_s"] == 358.0 and out["end_to_end_wall_s"] == 500.0 and out["outside_sweep_s"] == 142.0
    assert out["summed_run_s"] == 450.0 and out["interrupted_s"] == 200.0
    assert out["per_group"] == {
        "prediction/ballistic/neural_field": {"runs": 1, "run_s": 100.0},
        "prediction/ballistic/vae_lstm": {"runs": 1, "run_s": 150.0},
    }
    # the shares are of the finished runs' 250 s: 230 s of training
    assert out["shares"]["training"] == round(230 / 250, 3)
