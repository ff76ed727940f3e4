"""``rehab workspace fivebar|serial2r``: the design analysis of ROBOTS.md (tables, PNGs, JSON)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from rehabdata.cli import add_json
from rehabdata.config import load_config
from rehabdata.errors import UserError
from rehabdata.kinematics import FiveBar, Serial2R, robot_from_config


class WorkspaceArgumentError(UserError):
    """A bad argument to ``rehab workspace``."""


def _public(d: dict) -> dict:
    """Drop private (``_``) entries and make arrays JSON lists with None for NaN."""
    out = {}
    for k, v in d.items():
        if k.startswith("_"):
            continue
        if isinstance(v, np.ndarray):
            v = v.tolist()  # NaN becomes None in rehabdata.cli._clean
        out[k] = v
    return out


def _fivebar_robot(args: argparse.Namespace) -> FiveBar:
    if args.config is None:
        return FiveBar()
    cfg = load_config(args.config)
    if cfg.robot.model != "fivebar":
        raise WorkspaceArgumentError(
            f"{args.config}: robot.model is {cfg.robot.model!r}, not fivebar"
        )
    return robot_from_config(cfg.robot)


def run_fivebar(
    *,
    ratio_sweep: bool = True,
    ellipse: bool = True,
    robot: FiveBar | None = None,
    out: Path | None = None,
) -> dict:
    """The five-bar analyses (1-2 with ``ratio_sweep``, 3 with ``ellipse``) as one flat dict."""
    from rehabdata import workspace as ws

    result: dict = {"robot": "fivebar"}
    figures: list[str] = []
    if ratio_sweep:
        s = ws.ratio_sweep()
        if out is not None:
            from rehabdata.workspace_plots import plot_ratio_sweep

            figures += plot_ratio_sweep(s, out)
        sub = slice(None, None, 20)  # 100 radii per curve in the JSON
        s["r_over_rmax"] = s["r_over_rmax"][sub]
        s["dexterity"] = np.where(s["within_stops"], s["dexterity"], np.nan)[:, sub]
        s.pop("within_stops")
        s["dexterity_within_stops"] = s.pop("dexterity")
        result.update(_public(s))
    if ellipse:
        e = ws.place_ellipse(robot or FiveBar())
        if out is not None:
            from rehabdata.workspace_plots import plot_ellipse

            figures += plot_ellipse(e, out)
        result.update(_public(e))
    if out is not None:
        result["figures"] = figures
    return result


def run_serial2r(
    *,
    mount: str = "tabletop",
    l1: float = 0.2,
    l2: float = 0.2,
    shoulder: tuple[float, float] | None = None,
    upper_arm: float | None = None,
    forearm: float | None = None,
    out: Path | None = None,
) -> dict:
    """Reachable set, singular set and ROM coverage of the serial arm on one mount."""
    from rehabdata import workspace as ws

    robot = Serial2R(l1=l1, l2=l2, mount=mount)
    summary = ws.serial2r_summary(robot)
    rom = ws.rom_coverage(
        robot,
        shoulder=shoulder,
        upper_arm=ws.UPPER_ARM_M if upper_arm is None else upper_arm,
        forearm=ws.FOREARM_HAND_M if forearm is None else forearm,
    )
    if rom["poses"] == 0:  # (every row would read 0 %: a wrong shoulder or arm, not a finding)
        raise WorkspaceArgumentError(
            f"the patient's hand reaches no point of the robot's workspace from the shoulder "
            f"at {_fmt(rom['shoulder_m'])} m (upper arm {rom['upper_arm_m']:g} m, forearm and "
            f"hand {rom['forearm_hand_m']:g} m): check --shoulder, --upper-arm and --forearm"
        )
    result = {"robot": "serial2r", **_public(summary), **_public(rom)}
    if out is not None:
        from rehabdata.workspace_plots import plot_serial2r

        result["figures"] = plot_serial2r(summary, rom, out)
    return result


def _positive(name: str, v: float | None) -> None:
    if v is not None and not (math.isfinite(v) and 0.01 <= v <= 2.0):
        raise WorkspaceArgumentError(f"{name} = {v!r} must be a length in [0.01, 2] m")


def _out(args: argparse.Namespace) -> Path | None:
    """``--out``, never a session folder or one inside it."""
    if not args.out:
        return None
    from rehabdata.recorders.manifest import refuse_inside_session

    refuse_inside_session(args.out, "a workspace plot")
    return Path(args.out)


def _fivebar(args: argparse.Namespace) -> dict:
    both = not args.ratio_sweep and not args.ellipse
    return run_fivebar(
        ratio_sweep=args.ratio_sweep or both,
        ellipse=args.ellipse or both,
        robot=_fivebar_robot(args),
        out=_out(args),
    )


def _serial2r(args: argparse.Namespace) -> dict:
    for name in ("l1", "l2", "upper_arm", "forearm"):
        _positive(f"--{name.replace('_', '-')}", getattr(args, name))
    if args.shoulder is not None and not all(math.isfinite(v) for v in args.shoulder):
        raise WorkspaceArgumentError(f"--shoulder {args.shoulder} must be two finite numbers (m)")
    return run_serial2r(
        mount=args.mount,
        l1=args.l1,
        l2=args.l2,
        shoulder=tuple(args.shoulder) if args.shoulder else None,
        upper_arm=args.upper_arm,
        forearm=args.forearm,
        out=_out(args),
    )


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def render_fivebar(result: dict, args: argparse.Namespace | None = None) -> None:
    if "ratios" in result:
        print(
            f"Five-bar ratio sweep (l1 + l2 = {result['total_length_m']:.2f} m, "
            "elbow angle within the stops)"
        )
        print(f"{'l1/l2':>6}  {'global':>7}  {'area-wt':>7}")
        for r, g, a in zip(
            result["ratios"],
            result["global_dexterity"],
            result["area_weighted_dexterity"],
            strict=True,
        ):
            print(f"{r:6.2f}  {g:7.4f}  {a:7.4f}")
        print(
            f"best ratio {result['best_ratio']:.2f}: global dexterity "
            f"{result['best_global_dexterity']:.4f}"
        )
    if "ellipse_center_m" in result:
        if "ratios" in result:
            print()
        print(f"Five-bar L = {_fmt(result['link_length_m'])} m, user ellipse 600 x 280 mm")
        for k in (
            "ellipse_center_m",
            "ellipse_mean_dexterity",
            "ellipse_center_dexterity",
            "ellipse_min_dexterity",
            "fraction_above_0_8",
            "workspace_area_m2",
            "workspace_mean_dexterity",
        ):
            print(f"  {k:26s} {_fmt(result[k])}")
    for f in result.get("figures", []):
        print(f"wrote {f}")


def render_serial2r(result: dict, args: argparse.Namespace | None = None) -> None:
    print(f"Serial 2R, {result['mount']} mount, links {_fmt(result['links_m'])} m")
    print(
        f"  reach {_fmt(result['reach_m'])} m, reachable area {result['reachable_area_m2']:.4f}"
        f" m^2 (annulus {result['annulus_area_m2']:.4f}); singular (det J = 0) at r = "
        f"{_fmt(result['singular_radii_m'])} m; {100 * result['fraction_near_singular']:.1f} % "
        f"of the area has |sin theta2| < 0.1"
    )
    print(
        f"  patient shoulder {_fmt(result['shoulder_m'])} m, upper arm "
        f"{result['upper_arm_m']} m, forearm+hand {result['forearm_hand_m']} m"
    )
    print(f"  {'joint':9s} {'movement':10s} {'clinical':>10s}  {'reached':>16s}  {'share':>5s}")
    for r in result["rom"]:
        mark = "yes" if r["covered"] else ("n/a" if r["note"] else "no")
        print(
            f"  {r['joint']:9s} {r['movement']:10s} {r['range_deg']:>10s}  "
            f"{_fmt(r['reached_deg']):>16s}  {100 * r['fraction']:4.0f}%  {mark} {r['note']}"
        )
    for f in result.get("figures", []):
        print(f"wrote {f}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("workspace", help="workspace and design analysis of the robots")
    ws = p.add_subparsers(dest="workspace_robot", metavar="ROBOT", parser_class=type(p))
    ws.required = True
    fb = ws.add_parser("fivebar", help="ratio sweep and user-ellipse placement (ROBOTS.md 1)")
    fb.add_argument("--ratio-sweep", action="store_true", help="dexterity against l1/l2")
    fb.add_argument("--ellipse", action="store_true", help="dexterity map and ellipse placement")
    fb.add_argument("--config", metavar="FILE", help="five-bar geometry, limits and stops")
    fb.add_argument("--out", metavar="DIR", help="write PNG figures here")
    add_json(fb)
    fb.set_defaults(func=_fivebar, render=render_fivebar)
    s2 = ws.add_parser("serial2r", help="reachable set, singularities and ROM coverage")
    s2.add_argument("--mount", choices=("tabletop", "vertical"), default="tabletop")
    s2.add_argument("--l1", type=float, default=0.2, help="robot link 1 [m] (0.2)")
    s2.add_argument("--l2", type=float, default=0.2, help="robot link 2 [m] (0.2)")
    s2.add_argument(
        "--shoulder",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="patient shoulder in the robot frame [m] (tabletop 0 -0.30, vertical 0 -0.10)",
    )
    s2.add_argument("--upper-arm", type=float, help="upper arm length [m] (0.33)")
    s2.add_argument("--forearm", type=float, help="forearm + hand to the grip [m] (0.35)")
    s2.add_argument("--out", metavar="DIR", help="write PNG figures here")
    add_json(s2)
    s2.set_defaults(func=_serial2r, render=render_serial2r)
