"""bfloat16 autocast against float32 for the frozen arm world models' replays (no gradient).

    python bench/replay_precision.py                     # 256 exploratory episodes, 3 repeats
    python bench/replay_precision.py --episodes 128 --repeat 5 --models neural_field

The catch predictor's data are the frozen world model's reconstructions of real episodes
(`nfwm.experiments.catching.views_of`): 1,024 exploratory episodes, their ball-counterfactual
replays and 512 with the ball removed, 2,560 at the quick preset, plus 128 held-out ones and
the ball probe's. A catching run replays them in the precision its stages train in
(`train.precision`, bfloat16 on AMX): this measures what that saves. One process, one thread,
world models of the quick preset freshly initialised (their weights do not change the cost);
after one warm-up each, `--repeat` rounds alternate float32 and bfloat16, the best time of each
kept. `speedup` is float32's time over bfloat16's; `rel_mse_diff` the mean squared difference of
the two replays over the float32 replay's mean square. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from _common import cpu_model
from nfwm.config import resolve
from nfwm.experiments import catching
from nfwm.models import build_model
from nfwm.training import cpu_has_amx
from nfwm.worlds import make_world

MODELS = ["neural_field", "vae_lstm", "conv_lstm"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", choices=MODELS, default=MODELS)
    ap.add_argument("--episodes", type=int, default=256, help="exploratory episodes (x 2.5 replayed)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = resolve("quick", "catching", "arm", "physics")
    s, world = catching.settings(cfg), make_world("arm", **cfg.data.world)
    n_obs = cfg.data.n_observed
    rollout = catching.predictor_episodes(world, args.episodes, 0, n_obs, s.catch_predictor)
    results = []
    for name in args.models:
        wm_cfg = resolve("quick", "catching", "arm", name)
        torch.manual_seed(0)
        model = build_model(name, frame_shape=world.frame_shape, motor_dim=world.action_dim, **wm_cfg.model.kwargs)
        model.eval().requires_grad_(False)
        best, views = {}, {}
        for r in range(args.repeat + 1):  # round 0 is the warm-up
            for precision in ("float32", "bfloat16"):
                t0 = time.perf_counter()
                views[precision] = catching.views_of(model, rollout, n_obs, "cpu", precision)
                dt = time.perf_counter() - t0
                if r > 0:
                    best[precision] = min(best.get(precision, float("inf")), dt)
        diff = ((views["bfloat16"] - views["float32"]) ** 2).mean() / (views["float32"] ** 2).mean()
        results.append(
            {
                "model": name,
                "episodes_replayed": len(rollout.frames),
                "float32_s": round(best["float32"], 3),
                "bfloat16_s": round(best["bfloat16"], 3),
                "speedup": round(best["float32"] / best["bfloat16"], 2),
                "rel_mse_diff": float(f"{float(diff):.3g}"),
            }
        )
    print(
        json.dumps(
            {
                "cpu": cpu_model(),
                "cpu_has_amx": cpu_has_amx(),
                "torch": torch.__version__,
                "python": platform.python_version(),
                "threads": args.threads,
                "repeat": args.repeat,
                "results": results,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
