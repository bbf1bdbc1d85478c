"""The study server's command line: `python -m goalcycle_suite.study serve STUDY.toml`.

    python -m goalcycle_suite.study serve studies/example.toml            # 127.0.0.1:8000
    python -m goalcycle_suite.study serve studies/example.toml --host 0.0.0.0 --port 8080
    python -m goalcycle_suite.study check studies/example.toml            # parse only

It binds 127.0.0.1 unless --host says otherwise, prints the participants' address and
the experimenter page's address with its token (GOALCYCLE_STUDY_TOKEN sets the token),
and stops on Ctrl-C (SIGINT) or SIGTERM after finishing every open recording.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from goalcycle_suite.study.studyfile import StudyError, load_study

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
DEFAULT_OUT = os.path.join("runs", "study")
MAX_FRAME = 1 << 20  # the WebSocket layer refuses larger frames; the page's limit is 4 KiB


def serve(args) -> int:
    import uvicorn

    from goalcycle_suite.study.server import create_app
    study = load_study(args.study)
    if args.nice is not None:
        try:  # a negative value needs root or CAP_SYS_NICE
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
        except OSError as error:
            print(f"warning: --nice {args.nice}: {error}", file=sys.stderr)
    token = os.environ.get("GOALCYCLE_STUDY_TOKEN") or None
    app = create_app(study, args.out, token=token, warmup=not args.no_warmup)
    server = app.state.study_server
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
    base = f"http://{shown}:{args.port}"
    print(f"study {study.name!r}: {len(study.trials)} trials; recordings in {server.out}",
          flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: listening on {args.host}, not only this machine: participants on "
              "the network can reach the page; use HTTPS (a reverse proxy) beyond a lab",
              file=sys.stderr, flush=True)
    print(f"participants: {base}/", flush=True)
    print(f"experimenter: {base}/experimenter?token={server.token}", flush=True)
    config = uvicorn.Config(app, host=args.host, port=args.port, log_level=args.log_level,
                            ws_max_size=MAX_FRAME, ws_ping_interval=20.0,
                            ws_ping_timeout=20.0, timeout_graceful_shutdown=10,
                            access_log=args.log_level == "debug")
    try:
        uvicorn.Server(config).run()
    except KeyboardInterrupt:  # uvicorn raises the caught SIGINT again once it has stopped
        pass
    print("stopped; every recording is closed", flush=True)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m goalcycle_suite.study",
                                     description="GoalCycle3D human studies in the browser")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("serve", help="run the study server")
    p.add_argument("study", help="the study file (TOML)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--out", default=DEFAULT_OUT,
                   help="output folder; recordings go to OUT/<study name>/<participant>/")
    p.add_argument("--no-warmup", action="store_true",
                   help="skip building and stepping the first trial's world at start")
    p.add_argument("--nice", type=int, default=None,
                   help="the server's scheduling priority (e.g. -10, with root or "
                        "CAP_SYS_NICE, on a machine that is also busy with other work: the "
                        "steps are due every 33 ms and their lateness is mostly waiting "
                        "for a CPU)")
    p.add_argument("--log-level", default="warning",
                   choices=["critical", "error", "warning", "info", "debug"])
    c = sub.add_parser("check", help="parse a study file and print its trials")
    c.add_argument("study")
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.WARNING)
                        if hasattr(args, "log_level") else logging.WARNING)
    try:
        if args.command == "check":
            study = load_study(args.study)
            for i, t in enumerate(study.trials):
                print(f"{i + 1:2d}. {t.name}: {t.world}, co-player {t.coplayer}, "
                      f"dropout {t.dropout}, {t.length} steps")
            return 0
        return serve(args)
    except StudyError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
