"""nfwm: neural fields as world models.

Motor-gated neural fields, the VAE-LSTM and ConvLSTM baselines, three worlds
(ballistic, puck, arm catching), and the experiments, statistics and figures of
"Neural Fields as World Models".

    import nfwm
    model = nfwm.from_pretrained("ballistic")   # a shipped name, a run directory or a checkpoint file
    run = nfwm.load_run(run_dir)                # a run's config, metrics and trained models

`import nfwm` loads nothing else: the two names above import `nfwm.api` (and torch) on first use.
The rest of the API lives in the subpackages (docs/api.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__version__ = "0.1.0"
__all__ = ["__version__", "from_pretrained", "load_run"]

if TYPE_CHECKING:
    from .api import from_pretrained, load_run


def __getattr__(name: str):
    if name in ("from_pretrained", "load_run"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
