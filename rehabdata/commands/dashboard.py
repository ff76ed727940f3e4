"""``rehab dashboard --data DIR (--out SITE/ | --serve [--port N])``: the therapist dashboard."""

from __future__ import annotations

import argparse
import datetime as dt
import errno
import functools
import http.server
import shutil
import sys
import tempfile
from pathlib import Path

from rehabdata.cli import add_json

HOST = "127.0.0.1"


def _today(text: str | None) -> dt.datetime | None:
    from rehabdata.analysis.dashboard import DashboardError

    if not text:
        return None
    try:
        d = dt.date.fromisoformat(text)
    except ValueError:
        raise DashboardError(f"--today must be a date like 2026-03-14, not {text!r}") from None
    return dt.datetime(d.year, d.month, d.day, 23, 59, 59, tzinfo=dt.UTC)


def make_server(site: Path, port: int) -> http.server.ThreadingHTTPServer:
    """An HTTP server for ``site`` on 127.0.0.1 only; a busy port is a clear user error."""
    from rehabdata.analysis.dashboard import DashboardError

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, fmt: str, *args) -> None:  # requests go to stderr, briefly
            sys.stderr.write(f"{self.address_string()} {fmt % args}\n")

    handler = functools.partial(Quiet, directory=str(site))
    if not 0 <= port <= 65535:
        raise DashboardError(f"--port {port}: must be in 0-65535")
    try:
        return http.server.ThreadingHTTPServer((HOST, port), handler)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise DashboardError(
                f"port {port} on {HOST} is already in use; pick another with --port"
            ) from None
        raise DashboardError(f"cannot serve on {HOST}:{port} ({e.strerror})") from None


def _dashboard(args: argparse.Namespace) -> dict | None:
    from rehabdata.analysis.dashboard import DashboardError, build, check_out

    if not args.out and not args.serve:
        raise DashboardError("give --out SITE/ to build the site, or --serve to serve it")
    from rehabdata.datasets.catalog import catalog_file, existing_data_dir

    if not Path(args.data).is_dir():
        raise DashboardError(f"{args.data}: no such data folder")
    existing_data_dir(args.data)  # (not a session's or a patient's folder)
    today = _today(args.today)
    if args.out:  # a folder of the user's, or the data folder, is never written into
        check_out(Path(args.out), args.data)
        cat = catalog_file(args.catalog) if args.catalog else None
        if cat is not None:
            cat, site = cat.resolve(), Path(args.out).resolve()
            if site in cat.parents:  # (published with the site: every score)
                raise DashboardError(
                    f"--catalog {args.catalog} is inside --out {args.out}: the site would carry "
                    "the catalog; keep it outside"
                )
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="rehab-dashboard-"))
    try:
        server = make_server(out, args.port) if args.serve else None  # fail fast: a busy port
        print(f"building the dashboard from {args.data} into {out}", file=sys.stderr)
        result = build(args.data, out, catalog=args.catalog, today=today)
        if server is None:
            return result
        host, port = server.server_address[:2]
        url = f"http://{host}:{port}/index.html"
        print(f"serving {out} at {url} (Ctrl-C stops)", file=sys.stderr, flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()
        return {**result, "url": url}
    finally:
        if not args.out:  # the temporary site of --serve goes with the server
            shutil.rmtree(out, ignore_errors=True)


def _render(result: dict, args: argparse.Namespace) -> None:
    print(
        f"dashboard: {result['patients']} patients, {result['sessions']} sessions, "
        f"{result['alerts']} alerts, {len(result['pages'])} pages, {len(result['csv'])} CSV "
        f"files in {result['site']}"
    )
    for f in result.get("index_failed") or []:
        print(f"  skipped {f.get('path')}: {f.get('error')}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dashboard", help="build or serve the therapist dashboard (static site)")
    p.add_argument("--data", required=True, metavar="DIR", help="data folder DIR/<patient>/<id>/")
    p.add_argument(
        "--out",
        metavar="SITE",
        help="write the static site into this folder: a new or empty one, or a site built there "
        "before (files you added to it are kept); never the data folder, nor one inside it",
    )
    p.add_argument("--serve", action="store_true", help=f"serve the site on {HOST}")
    p.add_argument("--port", type=int, default=8765, help="port for --serve (default 8765)")
    p.add_argument("--catalog", metavar="URL|DIR", help="catalog (default DIR/catalog.sqlite)")
    p.add_argument("--today", metavar="YYYY-MM-DD", help="reference day for adherence (UTC)")
    add_json(p)
    p.set_defaults(func=_dashboard, render=_render)
