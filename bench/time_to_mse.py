"""Training time each model of a finished Experiment 1 sweep took to reach a blind-step MSE.

    python bench/time_to_mse.py runs                      # ballistic, the default targets
    python bench/time_to_mse.py runs --world puck --targets 0.0030 0.0028

Reads every `RUNS/prediction/WORLD/MODEL/seedK/world_model/metrics.jsonl`: the runs log
the blind MSE on the first 64 test sequences every `train.eval_every` steps (`eval`)
beside the training wall time so far (`wall_s`, which includes those evaluations). For
each target, the first logged time at which a run's MSE is below it (or null). The
logged MSE is on the 64-sequence probe, so a run can cross a target there that its final
full-test MSE does not, and the times have the resolution of eval_every (100 steps at
the quick preset): they are upper bounds. The runs of one sweep ran side by side under
the same conditions (two at a time, one thread each), which is what makes the times
comparable. The default targets: 0.95 and 0.90 of the empty-frame MSE of the full test
set, and the VAE-LSTM's median final test MSE. Prints one JSON object with per-seed
times, medians, and each model's median over the neural field's.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def curve(path: Path) -> list[tuple[float, float]]:
    """(wall_s, test_blind_mse) at every logged evaluation, in order."""
    out = []
    for line in path.read_text().splitlines():
        row = json.loads(line)
        if "eval" in row and row["eval"] and "test_blind_mse" in row["eval"]:
            out.append((row["wall_s"], row["eval"]["test_blind_mse"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs")
    ap.add_argument("--world", default="ballistic")
    ap.add_argument("--targets", type=float, nargs="*", default=None)
    args = ap.parse_args()
    root = Path(args.runs) / "prediction" / args.world
    models = sorted(p.name for p in root.iterdir() if p.is_dir())
    runs = {m: sorted(p for p in (root / m).glob("seed*") if (p / "metrics.json").exists()) for m in models}
    finals = {m: [json.loads((p / "metrics.json").read_text())["blind_mse"] for p in ps] for m, ps in runs.items()}
    targets = args.targets
    if targets is None:
        any_run = next(p for ps in runs.values() for p in ps)
        empty = json.loads((any_run / "metrics.json").read_text())["references"]["empty_frame"]
        targets = [0.95 * empty, 0.90 * empty]
        if finals.get("vae_lstm"):
            targets.append(statistics.median(finals["vae_lstm"]))
    out = {"world": args.world, "targets": targets, "models": {}}
    for m, ps in runs.items():
        per_target = []
        for target in targets:
            seconds = []
            for p in ps:
                c = curve(p / "world_model" / "metrics.jsonl")
                hit = next((w for w, mse in c if mse < target), None)
                seconds.append(hit)
            reached = [s for s in seconds if s is not None]
            per_target.append(
                {
                    "target": target,
                    "seconds_per_seed": seconds,
                    "median_s": statistics.median(reached) if len(reached) == len(seconds) else None,
                }
            )
        out["models"][m] = {
            "seeds": [p.name for p in ps],
            "final_mse": finals[m],
            "total_train_s": [curve(p / "world_model" / "metrics.jsonl")[-1][0] for p in ps],
            "to_target": per_target,
        }
    nf = out["models"].get("neural_field")
    if nf:
        for v in out["models"].values():
            v["median_over_neural_field"] = [
                (t["median_s"] / n["median_s"]) if t["median_s"] and n["median_s"] else None
                for t, n in zip(v["to_target"], nf["to_target"])
            ]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
