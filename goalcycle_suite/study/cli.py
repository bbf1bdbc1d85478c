"""The study server's command line: `python -m goalcycle_suite.study serve STUDY.toml`.

    python -m goalcycle_suite.study serve studies/example.toml            # 127.0.0.1:8000
    python -m goalcycle_suite.study serve studies/example.toml --host 0.0.0.0 --port 8080
    python -m goalcycle_suite.study check studies/example.toml            # parse only

It binds 127.0.0.1 unless --host says otherwise (a port already taken is an error
before anything else happens), warms up every kind of trial, then prints the
participants' address and the experimenter page's address with its token
(GOALCYCLE_STUDY_TOKEN sets the token), and stops on Ctrl-C (SIGINT) or SIGTERM after
finishing every open recording. The output folder is --out (relative to the current
folder, as any path on a command line), else the study file's `out` (relative to the
study file, as its other paths), else runs/study in the current folder.

The server renders nothing (the page draws the world): unless MUJOCO_GL says otherwise,
the command sets it to "disable" before MuJoCo is loaded, so that dm_control does not
probe for a display (its "GLFWError: X11: The DISPLAY environment variable is missing"
read like a failure).
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys

from goalcycle_suite.study.studyfile import StudyError, load_study

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
DEFAULT_OUT = os.path.join("runs", "study")
MAX_FRAME = 1 << 20  # the WebSocket layer refuses larger frames; the page's limit is 4 KiB


def bind(host: str, port: int) -> socket.socket:
    """The listening socket, bound before anything is printed or built: a taken port is
    a StudyError naming it."""
    if not 0 <= port <= 65535:
        raise StudyError(f"--port {port} is not a port number (0-65535)")
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE)
    except socket.gaierror as error:
        raise StudyError(f"--host {host!r} is not an address of this machine: "
                         f"{error.strerror}") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as error:
        sock.close()
        raise StudyError(f"--port {port}: {host}:{port} cannot be listened on "
                         f"({error.strerror}); another server (a study server still "
                         "running?) has it: stop it or choose another --port") from None
    sock.set_inheritable(True)
    return sock


def _autogroup() -> bool:
    """Whether Linux's autogroup scheduling is on (CPU shares per session first)."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return f.read().strip() == "1"
    except OSError:
        return False


def serve(args) -> int:
    study = load_study(args.study)
    out = args.out if args.out is not None else (study.out or DEFAULT_OUT)
    sock = bind(args.host, args.port)
    import uvicorn

    from goalcycle_suite.study.server import create_app
    if args.nice is not None:
        try:  # a negative value needs root or CAP_SYS_NICE
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
        except OSError as error:
            print(f"warning: --nice {args.nice}: {error}", file=sys.stderr)
        if _autogroup():
            print(f"note: --nice {args.nice} counts only against this terminal session's "
                  "other processes: the kernel shares the CPUs between sessions first "
                  "(sched_autogroup_enabled = 1); to raise the session's own share, "
                  "run `echo -10 | sudo tee /proc/$$/autogroup` in it before serving "
                  "(docs/studies.md, Load)", file=sys.stderr, flush=True)
    token = os.environ.get("GOALCYCLE_STUDY_TOKEN") or None
    app = create_app(study, out, token=token, warmup=not args.no_warmup)
    server = app.state.study_server
    port = sock.getsockname()[1]
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
    base = f"http://{shown}:{port}"
    print(f"study {study.name!r}: {len(study.trials)} trials, at most "
          f"{study.max_playing} playing at once; recordings in {server.out}", flush=True)
    for row in server.recovered:
        print(f"recovered {row['participant']}/{row['file']}: {row['steps']} steps of "
              f"trial {row['trial']!r} left by a crash (listed as interrupted)", flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: listening on {args.host}, not only this machine: participants on "
              "the network can reach the page; use HTTPS (a reverse proxy) beyond a lab",
              file=sys.stderr, flush=True)
    if not args.no_warmup:
        kinds = len({t.kind for t in study.trials})
        print(f"warming up {kinds} kind{'s' * (kinds != 1)} of trial...", flush=True)

    class Server(uvicorn.Server):
        async def startup(self, sockets=None):
            await super().startup(sockets=sockets)
            if not self.should_exit:  # listening, warmed up: the addresses work now
                print(f"participants: {base}/", flush=True)
                print(f"experimenter: {base}/experimenter?token={server.token}", flush=True)

    config = uvicorn.Config(app, log_level=args.log_level,
                            ws_max_size=MAX_FRAME, ws_ping_interval=20.0,
                            ws_ping_timeout=20.0, timeout_graceful_shutdown=10,
                            access_log=args.log_level == "debug")
    try:
        Server(config).run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn raises the caught SIGINT again once it has stopped
        pass
    finally:
        sock.close()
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
    p.add_argument("--out", default=None,
                   help="output folder, relative to the current folder; recordings go to "
                        "OUT/<study name>/<participant>/ (default: the study file's `out`, "
                        f"relative to the study file, else {DEFAULT_OUT} here)")
    p.add_argument("--no-warmup", action="store_true",
                   help="skip building and playing a short world of every kind of trial "
                        "at start (its first participant then waits for numba's kernels, "
                        "and so does everyone playing then)")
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
    # This command owns its process: the server draws nothing, so MuJoCo's rendering is
    # off unless the caller chose a backend (dm_control reads this when first imported).
    os.environ.setdefault("MUJOCO_GL", "disable")
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.WARNING)
                        if hasattr(args, "log_level") else logging.WARNING)
    try:
        if args.command == "check":
            study = load_study(args.study)
            print(f"study {study.name!r}: {len(study.trials)} trials, at most "
                  f"{study.max_playing} playing at once")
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
