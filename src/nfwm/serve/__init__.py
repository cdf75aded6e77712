"""`nfwm serve`: a local web page that shows a world model predicting, live.

    nfwm serve                          the shipped ballistic and arm fields
    nfwm serve --pretrained arm         one shipped field
    nfwm serve RUN_DIR                  a run directory, or a runs root (seed 0 of every model)

The page shows the true world, the model's prediction and the field's channel maps side by side:
launch a ball by dragging, or drive the arm with sliders, in the real world or in imagination
(docs/viewer.md). `catalog` loads what a source holds, `session` is one viewer's state machine
(no server needed), `app` the Starlette app. The web libraries are imported only here, in `main`
(the extra nfwm[serve]).
"""

from __future__ import annotations

import sys

from ..io import NfwmError

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def add_arguments(parser) -> None:
    """The arguments of `nfwm serve` (defined in nfwm.cli_args, which imports no torch)."""
    from ..cli_args import add_serve_arguments

    add_serve_arguments(parser)


def check_extra() -> None:
    """The web libraries of nfwm[serve], or a one-line NfwmError naming the install."""
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as exc:
        raise NfwmError(
            f"nfwm serve needs the web libraries ({exc.name} is missing): pip install nfwm[serve]"
        ) from None


def main(args) -> int:
    """`nfwm serve`: load the models, print the URL and serve until Ctrl-C."""
    if args.run_dir is not None and args.pretrained is not None:
        raise NfwmError("give RUN_DIR or --pretrained NAME, not both")
    if not 0 <= args.port <= 65535 or args.threads < 1:
        raise NfwmError("--port must be in 0..65535 (0: a free port) and --threads >= 1")
    check_extra()
    import torch

    from .app import listen, serve
    from .catalog import load

    torch.set_num_threads(args.threads)
    catalog = load(args.run_dir, args.pretrained)
    try:
        sock = listen(args.host, args.port)
    except OSError as exc:
        raise NfwmError(f"cannot listen on {args.host}:{args.port} ({exc.strerror}): pick another --port") from None
    host, port = sock.getsockname()[:2]
    if args.host not in LOOPBACK:
        print(
            f"nfwm: warning: serving on {args.host}: anyone who can reach port {port} of this machine "
            f"can use the viewer (it has no login); the default --host 127.0.0.1 serves this machine only",
            file=sys.stderr,
        )
    shown = ", ".join(f"{w} ({', '.join(e.models)})" for w, e in catalog.items())
    url_host = f"[{host}]" if ":" in host else host
    print(f"nfwm serve: http://{url_host}:{port}/  showing {shown}; Ctrl-C stops", flush=True)
    try:
        serve(catalog, sock, args.seed)
    except KeyboardInterrupt:
        pass
    return 0
