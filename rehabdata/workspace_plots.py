"""PNG figures of the workspace analysis (:mod:`rehabdata.workspace`), matplotlib Agg only."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, out: Path, name: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return str(path)


def plot_ratio_sweep(sweep: dict, out: Path) -> list[str]:
    """Dexterity against r/R_max per ratio (solid inside the stops), and global dexterity."""
    rho, d, keep = sweep["r_over_rmax"], sweep["dexterity"], sweep["within_stops"]
    ratios = sweep["ratios"]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    cmap = plt.get_cmap("viridis")
    show = [i for i, r in enumerate(ratios) if abs(r * 10 - round(r * 10)) < 1e-6]
    for i in show:
        c = cmap(i / max(len(ratios) - 1, 1))
        ax.plot(rho, d[i], color=c, lw=0.8, alpha=0.35)
        ax.plot(rho, np.where(keep[i], d[i], np.nan), color=c, lw=2, label=f"{ratios[i]:.1f}")
    ax.set_xlabel("r / R_max  (R_max = l1 + l2)")
    ax.set_ylabel("dexterity 1/cond(J^-1 K)")
    ax.set_title("Five-bar dexterity along the radius (bold: elbow angle within 30-150 deg)")
    ax.legend(title="l1/l2", ncol=2, fontsize=8)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    a = _save(fig, out, "fivebar_dexterity_vs_radius.png")
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(ratios, sweep["global_dexterity"], "o-", label="mean over r (stops)")
    ax.plot(ratios, sweep["area_weighted_dexterity"], "s--", ms=3, label="area-weighted")
    ax.axvline(sweep["best_ratio"], color="k", lw=0.8, ls=":")
    ax.axvline(1.0, color="r", lw=0.8, ls=":", label="design: 1")
    ax.set_xlabel("ratio l1 / l2  (l1 + l2 fixed)")
    ax.set_ylabel("global radial dexterity")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    b = _save(fig, out, "fivebar_global_dexterity.png")
    return [a, b]


def plot_ellipse(result: dict, out: Path) -> list[str]:
    """Dexterity map of the reachable workspace with the placed user ellipse."""
    g, ok, d = result["_map"]
    cx, cy = result["ellipse_center_m"]
    a, b = (v / 2 for v in result["ellipse_axes_m"])
    fig, ax = plt.subplots(figsize=(7, 4.6))
    m = ax.pcolormesh(g.xs, g.ys, np.ma.masked_invalid(d), shading="auto", vmin=0, vmax=1)
    ax.contour(g.xs, g.ys, np.nan_to_num(d), levels=[0.8], colors="w", linewidths=0.8)
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(cx + a * np.cos(t), cy + b * np.sin(t), "r-", lw=2, label="user ellipse 600x280 mm")
    ax.plot([cx], [cy], "r+")
    ax.plot([0], [0], "ko", label="base pivot O")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]  (patient on the -y side)")
    ax.set_title(
        f"Five-bar L = {result['link_length_m']} m: dexterity (white: 0.8); ellipse mean "
        f"{result['ellipse_mean_dexterity']:.3f}",
        fontsize=9,
    )
    fig.colorbar(m, ax=ax, label="dexterity")
    ax.legend(loc="lower right", fontsize=8)
    return [_save(fig, out, "fivebar_dexterity_map.png")]


def plot_serial2r(summary: dict, rom: dict, out: Path) -> list[str]:
    """Reachable set coloured by |sin theta2| (det J / l1 l2), the patient's shoulder and arm
    reach, and the ROM coverage bars."""
    g, ok, det, _ = summary["_map"]
    mount = summary["mount"]
    fig, (ax, bx) = plt.subplots(
        1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [1.1, 1]}, layout="constrained"
    )
    m = ax.pcolormesh(g.xs, g.ys, np.ma.masked_invalid(det), shading="auto", cmap="magma")
    t = np.linspace(0, 2 * np.pi, 200)
    for r in summary["singular_radii_m"]:
        if r > 0:
            ax.plot(r * np.cos(t), r * np.sin(t), "c--", lw=1)
    sx, sy = rom["shoulder_m"]
    reach = rom["upper_arm_m"] + rom["forearm_hand_m"]
    ax.plot([sx], [sy], "gs", label="patient shoulder")
    ax.plot(sx + reach * np.cos(t), sy + reach * np.sin(t), "g:", lw=1, label="arm reach")
    ax.plot([0], [0], "ko", label="robot base")
    lim = summary["reach_m"][1] + 0.05
    ax.set_xlim(min(-lim, sx - 0.05), max(lim, sx + 0.05))
    ax.set_ylim(min(-lim, sy - 0.05), max(lim, sy + 0.05))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]" + ("  (up)" if mount == "vertical" else ""))
    ax.set_title(
        f"Serial 2R ({mount}): reachable set, |det J|/(l1 l2); dashed: singular", fontsize=9
    )
    fig.colorbar(m, ax=ax, label="|sin theta2|  (0: singular)", shrink=0.8)
    ax.legend(loc="lower left", fontsize=7)
    rows = rom["rom"]
    labels = [f"{r['joint']} {r['movement']} ({r['range_deg']})" for r in rows]
    frac = [r["fraction"] for r in rows]
    colors = ["tab:green" if r["covered"] else ("0.7" if r["note"] else "tab:orange") for r in rows]
    bx.barh(labels, frac, color=colors)
    bx.set_xlim(0, 1)
    bx.invert_yaxis()
    bx.set_xlabel("fraction of the clinical range exercised")
    bx.set_title("ROM coverage (green: covered, grey: not in this plane)", fontsize=9)
    return [_save(fig, out, f"serial2r_{mount}.png")]
