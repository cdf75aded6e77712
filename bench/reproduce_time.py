"""Where the time of a finished `nfwm reproduce` went: per experiment, and data / training / analysis.

    python bench/reproduce_time.py runs                 # the runs directory of `make reproduce`
    python bench/reproduce_time.py runs --wall-s 2950   # also the end-to-end time measured outside
    python bench/reproduce_time.py runs --against old_runs   # beside another grid's times
    python bench/reproduce_time.py runs --wall-s 7900 5200  # a grid run in two parts (stopped, resumed)

Reads `RUNS/sweep.jsonl` (the sweep's own log: start and end of every run, of the sweep)
and each run's `metrics.json` (`wall_time_s`: the time of each phase inside the run).
Prints one JSON object:

    sweep_wall_s          first run start to sweep end (the grid, then the report); for a
                          grid run in parts (stopped, then the same command again) the sum of
                          the parts' spans, each from its first run start to its sweep end
    parts                 per sweep (each `sweep_start`): its span, the runs it finished and
                          the runs it stopped
    per_experiment        runs, summed run time (each run's wall time in its own process,
                          with the Python start-up), and the phases summed over its runs
    per_group             runs and summed run time per experiment/world/model
    interrupted_s         the run time of attempts a stop cut short (their work up to the last
                          checkpoint is kept, the rest is redone on resume); counted in
                          summed_run_s, not in the phases or the shares
    shares                of the finished runs' summed time: data generation, training, analysis
                          (evaluation, deployment, rollouts.npz, metrics.json) and the rest
                          (process start-up, imports, model building)
    outside_sweep_s       --wall-s minus sweep_wall_s: the set-up (virtualenv, install) and the
                          report with its figures, which run before and after the sweep (with
                          one --wall-s per part, their sum)
    against               with --against OTHER_RUNS: per group (experiment/world/model) the summed
                          run time here and there and their ratio, how many runs recorded the same
                          metrics.json to every digit but its timings (every stage's losses, the
                          evaluations), and the time ratio over those runs alone: the same
                          arithmetic, so the machine's own speed-up or slow-down between the grids

Phases: prediction runs record data / train / eval; catching runs record the world
model's test data (`data_world_model`), the world-model stage, the catch predictor's test
data (`data_catch_test`) and its stage, the policy stage (with its real-rate evaluations)
and deployment. The training data of the world model and of the catch predictor are
simulated inside their stages and count as training.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from datetime import datetime
from pathlib import Path

DATA = {"data", "data_world_model", "data_catch_test"}
ANALYSIS = {"eval", "deploy"}


def _time(row: dict) -> float:
    return datetime.fromisoformat(row["time"]).timestamp()


def _sweep_log(runs: Path) -> list[dict]:
    """The records of RUNS/sweep.jsonl."""
    return [json.loads(line) for line in (runs / "sweep.jsonl").read_text().splitlines() if line.strip()]


def _ends(records: list[dict], status: str) -> list[dict]:
    """The end records of the runs of a sweep log that ended with `status` ("done", "interrupted")."""
    return [r for r in records if r["event"] == "end" and r.get("status") == status]


def _finished(log: list[dict]) -> dict:
    """{run key: its end record} of the runs of a sweep log that finished."""
    return {r["run"]: r for r in _ends(log, "done")}


def _results(value):
    """Everything a run's metrics.json records but its timings: losses of every stage, evaluations,
    catch rates. Two runs that agree on all of it to every digit did the same arithmetic."""
    if isinstance(value, dict):
        return {k: _results(v) for k, v in value.items() if "wall" not in k and k not in ("time", "resumed")}
    if isinstance(value, list):
        return [_results(v) for v in value]
    return value


def against(runs: Path, other: Path) -> dict:
    """Run time per group (experiment/world/model) against the same runs of another grid, and
    which runs came out with the same numbers to every digit. The runs whose results are the same
    did the same arithmetic, so their time ratio is how much faster or slower the machine was."""
    ends, other_ends = _finished(_sweep_log(runs)), _finished(_sweep_log(other))
    groups = defaultdict(lambda: {"runs": 0, "run_s": 0.0, "against_s": 0.0, "same_results": 0})
    same = {"runs": 0, "run_s": 0.0, "against_s": 0.0}
    for key in sorted(set(ends) & set(other_ends)):
        mine = _results(json.loads((runs / key / "metrics.json").read_text()))
        theirs = _results(json.loads((other / key / "metrics.json").read_text()))
        g = groups[key.rsplit("/", 1)[0]]
        g["runs"] += 1
        g["run_s"] += ends[key]["wall_s"]
        g["against_s"] += other_ends[key]["wall_s"]
        if mine == theirs:
            g["same_results"] += 1
            same["runs"] += 1
            same["run_s"] += ends[key]["wall_s"]
            same["against_s"] += other_ends[key]["wall_s"]

    def rounded(d: dict) -> dict:
        ratio = round(d["run_s"] / d["against_s"], 3) if d["against_s"] else None
        return {**d, "run_s": round(d["run_s"], 1), "against_s": round(d["against_s"], 1), "ratio": ratio}

    return {
        "runs_dir": str(other),
        "groups": {k: rounded(v) for k, v in sorted(groups.items())},
        "runs_with_the_same_results": rounded(same),
    }


def _parts(log: list[dict]) -> list[dict]:
    """The sweeps of one runs directory, in order: a grid stopped and run again has several. Each
    spans from its first run start to its sweep end (or, if it has none, its last record)."""
    parts = []
    for r in log:
        if r["event"] == "sweep_start" or not parts:
            parts.append([])
        parts[-1].append(r)
    out = []
    for recs in parts:
        starts = [r for r in recs if r["event"] == "start"]
        ends = [r for r in recs if r["event"] == "sweep_end"]
        last = ends[-1] if ends else recs[-1]
        out.append(
            {
                "started": (starts or recs)[0]["time"],
                "span_s": round(_time(last) - _time(starts[0]), 1) if starts else 0.0,
                "ended_by_sweep_end": bool(ends),
                "runs_finished": len(_ends(recs, "done")),
                "runs_stopped": len(_ends(recs, "interrupted")),
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs")
    ap.add_argument(
        "--wall-s",
        type=float,
        nargs="+",
        default=None,
        help="end-to-end seconds measured outside (make reproduce); one per part for a grid run in parts",
    )
    ap.add_argument("--against", type=Path, default=None, help="another grid's runs directory to compare times with")
    args = ap.parse_args()
    runs = Path(args.runs)
    log = _sweep_log(runs)
    ends = _finished(log)
    parts = _parts(log)
    complete = bool(parts) and parts[-1]["ended_by_sweep_end"] and any(p["span_s"] for p in parts)
    sweep_wall = round(sum(p["span_s"] for p in parts), 1) if complete else None
    wall = None if args.wall_s is None else round(sum(args.wall_s), 1)
    interrupted_s = sum((r["wall_s"] for r in _ends(log, "interrupted")), 0.0)
    per = defaultdict(lambda: {"runs": 0, "run_s": 0.0, "phases_s": defaultdict(float)})
    groups = defaultdict(lambda: {"runs": 0, "run_s": 0.0})
    totals = defaultdict(float)
    for key, end in ends.items():
        exp = key.split("/")[0]
        metrics = json.loads((runs / key / "metrics.json").read_text())
        e = per[exp]
        e["runs"] += 1
        e["run_s"] += end["wall_s"]
        g = groups[key.rsplit("/", 1)[0]]
        g["runs"] += 1
        g["run_s"] += end["wall_s"]
        totals["run"] += end["wall_s"]
        for phase, seconds in metrics["wall_time_s"].items():
            e["phases_s"][phase] += seconds
            kind = "data" if phase in DATA else "analysis" if phase in ANALYSIS else "training"
            totals[kind] += seconds
    totals["rest"] = totals["run"] - totals["data"] - totals["training"] - totals["analysis"]
    out = {
        "runs_dir": str(runs),
        "finished_runs": len(ends),
        "sweep_wall_s": sweep_wall,
        "parts": parts,
        "end_to_end_wall_s": wall,
        "outside_sweep_s": None if wall is None or sweep_wall is None else round(wall - sweep_wall, 1),
        "summed_run_s": round(totals["run"] + interrupted_s, 1),
        "interrupted_s": round(interrupted_s, 1),
        "shares": {k: round(totals[k] / totals["run"], 3) for k in ("data", "training", "analysis", "rest")}
        if totals["run"]
        else None,
        "per_experiment": {
            k: {
                "runs": v["runs"],
                "run_s": round(v["run_s"], 1),
                "phases_s": {p: round(s, 1) for p, s in sorted(v["phases_s"].items())},
            }
            for k, v in sorted(per.items())
        },
        "per_group": {k: {"runs": v["runs"], "run_s": round(v["run_s"], 1)} for k, v in sorted(groups.items())},
    }
    if args.against is not None:
        out["against"] = against(runs, args.against)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
