"""``rehab config show|check``: the effective configuration and validation of a file."""

from __future__ import annotations

import argparse

import tomli_w

from rehabdata.cli import add_json
from rehabdata.config import load_config


def _show(args: argparse.Namespace) -> dict:
    return load_config(args.config).to_dict()


def _render_show(result: dict, args: argparse.Namespace) -> None:
    print(tomli_w.dumps(result), end="")


def _check(args: argparse.Namespace) -> dict:
    cfg = load_config(args.file)
    return {"ok": True, "file": str(args.file), "robot": cfg.robot.model, "digest": cfg.digest()}


def _render_check(result: dict, args: argparse.Namespace) -> None:
    print(f"{result['file']}: valid ({result['robot']}, digest {result['digest']})")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="show the effective configuration or check a file")
    cs = p.add_subparsers(dest="config_command", metavar="ACTION", parser_class=type(p))
    cs.required = True
    show = cs.add_parser("show", help="print the effective configuration as TOML")
    show.add_argument("--config", metavar="FILE", help="config file (default: built-in defaults)")
    add_json(show)
    show.set_defaults(func=_show, render=_render_show)
    check = cs.add_parser("check", help="validate a config file")
    check.add_argument("file", metavar="FILE")
    add_json(check)
    check.set_defaults(func=_check, render=_render_check)
