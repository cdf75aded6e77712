"""How the quick preset's VAE-LSTM recipe was chosen: blind MSE on validation sequences.

    python bench/vae_validation.py                                  # the quick preset's vae_lstm as it is
    python bench/vae_validation.py --model vae_lstm_pixel --set train.steps=400

Trains a VAE-LSTM (`--model`: vae_lstm, the latent-loss LSTM stage, or vae_lstm_pixel)
on ballistic seed 0 with the quick preset (plus `--set` overrides,
as `nfwm train` takes them) through `nfwm.training.fit`, one thread, and evaluates it on
`--n-val` sequences of seed `--val-seed` (4242), a seed neither the training data nor the
test set (nfwm.data.TEST_SEED) uses. Prints one JSON object: the blind MSE, the VAE's
reconstruction MSE of the blind frames, the trivial references, the failure-mode numbers,
and the evaluations logged during training.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import torch

from nfwm import data as datasets
from nfwm.analysis import metrics
from nfwm.config import resolve
from nfwm.experiments.prediction import TELEPORT_THRESHOLD_PX, evaluate
from nfwm.io import read_jsonl
from nfwm.models import build_model
from nfwm.training import fit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=["vae_lstm", "vae_lstm_pixel"], default="vae_lstm")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--val-seed", type=int, default=4242)
    ap.add_argument("--n-val", type=int, default=128)
    args = ap.parse_args()
    cfg = resolve(
        "quick", "prediction", "ballistic", args.model, seed=0, overrides=["train.threads=1", *args.overrides]
    )
    world, train = datasets.dataset("ballistic", cfg.data.n_train, cfg.data.seq_len, cfg.seed)
    _, val = datasets.dataset("ballistic", args.n_val, cfg.data.seq_len, args.val_seed)
    n_obs = cfg.data.n_observed
    torch.manual_seed(cfg.seed)
    model = build_model(args.model, frame_shape=world.frame_shape, motor_dim=0, **cfg.model.kwargs)

    @torch.no_grad()
    def val_eval(m) -> dict:
        preds = m.rollout(val.frames, None, n_obs)  # (N, T-1, 1, H, W)
        blind = val.frames[:, n_obs:]  # (N, T - n_obs, 1, H, W)
        recon = m.decode(m.encode(blind.flatten(0, 1))).unflatten(0, blind.shape[:2])
        return {
            "val_blind_mse": float(((preds[:, n_obs - 1 :] - blind) ** 2).mean()),
            "val_recon_mse": float(((recon - blind) ** 2).mean()),
        }

    with tempfile.TemporaryDirectory() as run_dir:
        t0 = time.perf_counter()
        fit(model, cfg, run_dir, train, eval_fn=val_eval, progress=False)
        seconds = time.perf_counter() - t0
        curve = [
            {"stage": r["stage"], "step": r["step"], **r["eval"]}
            for r in read_jsonl(f"{run_dir}/metrics.jsonl")
            if "eval" in r
        ]
    with torch.no_grad():
        preds = model.rollout(val.frames, None, n_obs)
    fm = evaluate(preds, val.frames, n_obs)["failure_modes"]
    print(
        json.dumps(
            {
                "overrides": args.overrides,
                "train_seconds": round(seconds, 1),
                **val_eval(model),
                "references": metrics.trivial_references(val.frames, n_obs),
                "failure_modes": {k: fm[k] for k in ("median", "p95", "max", "teleport_rate_sequence")},
                "threshold_px": TELEPORT_THRESHOLD_PX,
                "curve": curve,
                "torch": torch.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
