"""``rehab app``: the session app for the patient and the specialist (docs/app.md).

``rehab app --sim --patient P001 --data DATA`` serves the app on http://127.0.0.1:8765/ and
runs real sessions from it: the firmware emulator in wall-clock time, the control process and
the recorder process, writing ``DATA/<patient>/<session-id>/`` exactly like ``rehab record``.
``--host`` opts in to a LAN address; the printed URL then carries a one-time token, without
which the server answers 403. The specialist tab needs the PIN of ``[app] pin`` in the config.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from rehabdata.cli import add_json, seed_arg
from rehabdata.errors import UserError


def _app(args: argparse.Namespace) -> dict:
    from rehabdata.app.backend import SessionBackend
    from rehabdata.app.server import AppServer
    from rehabdata.config import load_config

    if not args.sim:
        raise UserError("only --sim is available here: a hardware session needs a board URL")
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port} must be in [0, 65535]")
    from rehabdata.recorders.manifest import validate_patient_id

    validate_patient_id(args.patient)  # (before any folder is made for it)
    cfg = load_config(args.config)
    backend = SessionBackend(
        cfg, args.data, args.patient, plan_file=args.plan, sim=True, seed=args.seed,
        lerobot=not args.no_lerobot,
    )  # fmt: skip
    from rehabdata.recorders.manifest import refuse_inside_session

    refuse_inside_session(args.data, "a new session")
    if not args.host.strip():  # (an empty host listens on every address, and no URL works)
        raise UserError("--host must name an address (default 127.0.0.1)")
    # a folder that cannot be made is said now, not when the patient presses Start
    (Path(args.data) / args.patient).mkdir(parents=True, exist_ok=True)
    backend.reserve_control_cpu()
    server = AppServer(
        backend, host=args.host, port=args.port, pin=backend.cfg.app.pin,
        rate_hz=backend.cfg.app.state_rate_hz,
    )  # fmt: skip
    # Ctrl-C and SIGTERM end the app cleanly from the moment its address is out (a signal
    # before the handlers were in place would end it as interrupted, its session unclosed)
    done = threading.Event()

    def on_signal(signum, frame) -> None:
        done.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    from rehabdata.rt import hangup_is_ours

    if hangup_is_ours():  # (not under nohup)
        signal.signal(signal.SIGHUP, on_signal)
    url = server.start()
    print(f"rehab app for {args.patient}: open {url}", file=sys.stderr, flush=True)
    if server.priority_refused:
        print(f"  note: the server runs at normal priority ({server.priority_refused}): under load "
              "STOP may take longer to reach the robot", file=sys.stderr)  # fmt: skip
    if not server.local:
        print("  LAN address: the token in this URL is needed to open the app.", file=sys.stderr)
    if args.open:
        import webbrowser

        # started from here, the browser inherits this process's CPU mask: it keeps off the
        # control loop's CPU (a browser already running opens a tab where it runs)
        if not webbrowser.open(url):
            print("  could not start a browser: open the URL above", file=sys.stderr)
    try:
        while not done.wait(0.5):
            if args.exit_after_session and backend.sessions and backend.session is None:
                break
    finally:
        backend.close()  # zero torque, files closed
        server.stop()
    return {
        "ok": True,
        "url": url,
        "sessions": [
            {k: s.get(k) for k in ("session_id", "folder", "status", "reps", "successes")}
            for s in backend.sessions
        ],
    }


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("app", help="serve the session app (patient view + specialist tab)")
    p.add_argument("--sim", action="store_true", help="simulated robot and virtual patient")
    p.add_argument("--patient", default="P001", help="pseudonymous patient id (default P001)")
    p.add_argument("--data", default="data", metavar="DIR", help="data folder (default ./data)")
    p.add_argument("--plan", metavar="FILE", help="plan TOML (default: the patient's plan.toml)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0: any free)")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; a LAN "
        "address needs the printed token)",
    )  # fmt: skip
    p.add_argument("--config", metavar="FILE", help="config file (default: built-in defaults)")
    p.add_argument("--seed", type=seed_arg, default=0, help="simulator and patient seed")
    p.add_argument("--no-lerobot", action="store_true", help="write only the MCAP")
    p.add_argument(
        "--open", action="store_true", help="open the app in the default browser (started "
        "from here, it keeps off the control loop's CPU)",
    )  # fmt: skip
    p.add_argument("--exit-after-session", action="store_true", help=argparse.SUPPRESS)
    add_json(p)
    p.set_defaults(func=_app)
