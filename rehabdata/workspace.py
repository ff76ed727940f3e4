"""Workspace and design analysis of the two robots (shared/ROBOTS.md section 1 analyses 1-3, and
section 2). Pure, vectorised functions; plotting lives in :mod:`rehabdata.workspace_plots`.

Five-bar (coaxial base pivot O): dexterity ``1/cond(J^-1 K)`` depends only on r = |OP|, so the
radial curves are evaluated on the +y axis. ``cond(J^-1 K) = cond(adj(J) K)`` because the two
differ by the scalar ``det J``; using the adjugate keeps the type II singularity finite (0).

Serial 2R: reachable set, ``det J = l1 l2 sin(theta2)`` map, and which clinical ranges of motion
(ROBOTS.md table) a patient whose hand holds the handle goes through, with the human arm modelled
as a planar 2-link arm (upper arm, forearm+hand) about a fixed shoulder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from rehabdata.errors import UserError
from rehabdata.kinematics import FiveBar, Serial2R

Array = np.ndarray


class WorkspaceError(UserError):
    """The requested analysis has no answer for these parameters (e.g. the ellipse fits
    nowhere)."""


#: Clinical ranges of motion of ROBOTS.md section 2: (joint, movement, lo_deg, hi_deg, text).
#: Shoulder extension is stated "0-40...60 deg"; 40 deg (the lower normal) is what must be covered.
ROM_TABLE: tuple[tuple[str, str, float, float, str], ...] = (
    ("shoulder", "flexion", 0.0, 180.0, "0-180"),
    ("shoulder", "extension", 0.0, 40.0, "0-40...60"),
    ("shoulder", "abduction", 0.0, 180.0, "0-180"),
    ("shoulder", "adduction", 0.0, 75.0, "0-75"),
    ("elbow", "flexion", 0.0, 150.0, "0-150"),
    ("elbow", "extension", -5.0, 0.0, "-5-0"),
)

#: Default patient (ROBOTS.md anthropometrics: upper arm 31-37 cm for men; hand 17-19 cm, so
#: forearm plus hand to the grip ~0.35 m) and shoulder positions in the robot frame, in metres.
UPPER_ARM_M = 0.33
FOREARM_HAND_M = 0.35
DEFAULT_SHOULDER_M = {"tabletop": (0.0, -0.30), "vertical": (0.0, -0.10)}


# --- five-bar: dexterity ---------------------------------------------------------------------


def dexterity_2x2(m: Array) -> Array:
    """sigma_min / sigma_max of each 2x2 matrix (..., 2, 2), closed form, 0 where m = 0.

    For a 2x2 matrix, sigma_max^2 + sigma_min^2 = ||m||_F^2 and sigma_max sigma_min = |det m|, so
    sigma_min / sigma_max = t - sqrt(t^2 - 1) with t = ||m||_F^2 / (2 |det m|) >= 1.
    """
    fro2 = np.sum(m * m, axis=(-2, -1))
    det = np.abs(m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        t = fro2 / (2 * det)
        d = np.where(det > 0, 1.0 / (t + np.sqrt(np.maximum(t * t - 1, 0.0))), 0.0)
    return np.where(np.isfinite(fro2), d, np.nan)


def fivebar_dexterity_pq(l1: float, q: Array, p: Array) -> Array:
    """Dexterity 1/cond(J^-1 K) of the five-bar at joint angles q (N, 2) with handle p (N, 2).

    J = [[x - l1 cos t1, y - l1 sin t1], [x - l1 cos t2, y - l1 sin t2]], K = diag(A, B),
    A = l1 (y - l1 sin t1) cos t1 - l1 (x - l1 cos t1) sin t1, B likewise (ROBOTS.md section 1).
    Taking p explicitly (not FK(q)) keeps the assembly mode of (q, p) whatever the branch.
    """
    q, p = np.asarray(q, float), np.asarray(p, float)
    x, y = p[..., 0], p[..., 1]
    c1, s1, c2, s2 = np.cos(q[..., 0]), np.sin(q[..., 0]), np.cos(q[..., 1]), np.sin(q[..., 1])
    j00, j01, j10, j11 = x - l1 * c1, y - l1 * s1, x - l1 * c2, y - l1 * s2
    a = l1 * (j01 * c1 - j00 * s1)
    b = l1 * (j11 * c2 - j10 * s2)
    # adj(J) K = [[j11 a, -j01 b], [-j10 a, j00 b]]
    m = np.stack([np.stack([j11 * a, -j01 * b], -1), np.stack([-j10 * a, j00 * b], -1)], -2)
    return dexterity_2x2(m)


def link_lengths(ratio: float | Array, total: float = 0.6) -> tuple[Array, Array]:
    """(l1, l2) with l1 / l2 = ratio and l1 + l2 = total."""
    ratio = np.asarray(ratio, float)
    return total * ratio / (1 + ratio), total / (1 + ratio)


def fivebar_radial(l1: float, l2: float, r: Array) -> tuple[Array, Array]:
    """Dexterity and proximal-distal (elbow) angle at radius r on the working branch.

    IK of ROBOTS.md on the +y axis: t1,2 = pi/2 +- psi, cos psi = (l1^2 + r^2 - l2^2) / (2 l1 r);
    the elbow angle gamma follows from r^2 = l1^2 + l2^2 - 2 l1 l2 cos(gamma). NaN where r is out
    of reach or, for l1 > l2, inside the type II circle r^2 < l1^2 - l2^2 (the other assembly mode,
    which the working branch cannot reach without crossing the singularity).
    """
    r = np.asarray(r, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (l1**2 + r**2 - l2**2) / (2 * l1 * r)
        cg = (l1**2 + l2**2 - r**2) / (2 * l1 * l2)
    ok = (np.abs(c) <= 1) & (r > 0) & (r**2 >= l1**2 - l2**2 - 1e-15)
    psi = np.arccos(np.clip(c, -1, 1))
    q = np.stack([np.pi / 2 + psi, np.pi / 2 - psi], -1)
    p = np.stack([np.zeros_like(r), r], -1)
    d = np.where(ok, fivebar_dexterity_pq(l1, q, p), np.nan)
    gamma = np.where(ok, np.arccos(np.clip(cg, -1, 1)), np.nan)
    return d, gamma


def ratio_sweep(
    ratios: Array | None = None,
    *,
    total: float = 0.6,
    stop_min_deg: float = 30.0,
    stop_max_deg: float = 150.0,
    n_r: int = 2001,
) -> dict:
    """ROBOTS.md section 1, analyses 1-2: dexterity against r/R_max for each ratio l1/l2 (with
    l1 + l2 = total = R_max fixed), and the global radial dexterity: the mean dexterity over the
    radii whose elbow angle lies within the stops (uniform in r; ``area_weighted`` weights each
    radius by r, the area swept on rotation about O).
    """
    ratios = np.round(np.arange(0.4, 1.6001, 0.05), 4) if ratios is None else np.asarray(ratios)
    rho = np.linspace(0.0, 1.0, n_r)[1:-1]  # r / R_max
    lo, hi = math.radians(stop_min_deg), math.radians(stop_max_deg)
    curves, kept, glob, area = [], [], [], []
    for ratio in ratios:
        l1, l2 = link_lengths(float(ratio), total)
        d, gamma = fivebar_radial(float(l1), float(l2), rho * total)
        keep = np.isfinite(d) & (gamma >= lo - 1e-12) & (gamma <= hi + 1e-12)
        curves.append(d)
        kept.append(keep)
        glob.append(float(d[keep].mean()) if keep.any() else 0.0)
        area.append(float(np.sum(d[keep] * rho[keep]) / np.sum(rho[keep])) if keep.any() else 0.0)
    i = int(np.argmax(glob))
    return {
        "total_length_m": total,
        "ratios": [float(r) for r in ratios],
        "global_dexterity": glob,
        "area_weighted_dexterity": area,
        "best_ratio": float(ratios[i]),
        "best_global_dexterity": glob[i],
        "r_over_rmax": rho,
        "dexterity": np.array(curves),
        "within_stops": np.array(kept),
    }


# --- five-bar: map and ellipse placement --------------------------------------------------------


@dataclass(frozen=True)
class Grid:
    """A regular grid of handle positions: ``xs`` (nx,), ``ys`` (ny,), ``points`` (ny*nx, 2)."""

    xs: Array
    ys: Array

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.ys), len(self.xs)

    @property
    def points(self) -> Array:
        xx, yy = np.meshgrid(self.xs, self.ys)
        return np.stack([xx.ravel(), yy.ravel()], -1)


def grid(x_range: tuple[float, float], y_range: tuple[float, float], step: float) -> Grid:
    n_x = int(round((x_range[1] - x_range[0]) / step)) + 1
    n_y = int(round((y_range[1] - y_range[0]) / step)) + 1
    return Grid(np.linspace(*x_range, n_x), np.linspace(*y_range, n_y))


def fivebar_map(robot: FiveBar, step: float = 0.002) -> tuple[Grid, Array, Array]:
    """Reachable mask and dexterity (NaN outside) over a grid covering the workspace."""
    reach = robot.l1 + robot.l2
    g = grid((-reach, reach), (-0.5 * reach, reach), step)
    p = g.points
    ok = robot.reachable(p)
    q = robot.inverse_kinematics(p, check=False)
    d = np.where(ok, fivebar_dexterity_pq(robot.l1, q, p), np.nan)
    return g, ok.reshape(g.shape), d.reshape(g.shape)


def ellipse_points(
    center: Array, a: float, b: float, n_boundary: int = 720, n_interior: int = 40
) -> tuple[Array, Array]:
    """Boundary points (n_boundary, 2) and a uniform interior lattice of an axis-aligned ellipse
    with semi-axes a (along x) and b (along y)."""
    t = np.linspace(0, 2 * np.pi, n_boundary, endpoint=False)
    boundary = np.stack([a * np.cos(t), b * np.sin(t)], -1) + center
    u = np.linspace(-1, 1, 2 * n_interior + 1)
    uu, vv = np.meshgrid(u, u)
    inside = uu**2 + vv**2 <= 1
    interior = np.stack([a * uu[inside], b * vv[inside]], -1) + center
    return boundary, interior


def place_ellipse(
    robot: FiveBar, major: float = 0.600, minor: float = 0.280, step: float = 0.002
) -> dict:
    """ROBOTS.md section 1, analysis 3: place the user ellipse (major axis along x, centre y > 0,
    axis-aligned) wholly inside the reachable workspace (reach, joint limits, stops) where its
    mean dexterity is largest.

    On the grid, feasible centres are the binary erosion of the reachable mask by the ellipse and
    the mean dexterity is the correlation of the dexterity map with the ellipse's indicator;
    candidates are then checked exactly on 720 boundary points and an interior lattice, best
    first, and the first that passes is returned.
    """
    g, ok, d = fivebar_map(robot, step)
    a, b = major / 2, minor / 2
    # the erosion uses the ellipse grown by 1.5 grid steps, so a grid-feasible centre nearly
    # always passes the exact check (the true boundary can cut between grid points)
    ga, gb = a + 1.5 * step, b + 1.5 * step
    kx, ky = int(math.ceil(ga / step)), int(math.ceil(gb / step))
    u = np.arange(-kx, kx + 1) * step
    v = np.arange(-ky, ky + 1) * step
    grown = (u[None, :] / ga) ** 2 + (v[:, None] / gb) ** 2 <= 1
    kern = (u[None, :] / a) ** 2 + (v[:, None] / b) ** 2 <= 1
    # binary erosion by counting unreachable cells under the (symmetric) kernel with an FFT
    # correlation: a direct erosion with a 300 x 140-cell structure is far too slow
    pad = ((ky, ky), (kx, kx))
    outside = np.pad(~ok, pad, constant_values=True).astype(float)
    feasible = signal.fftconvolve(outside, grown.astype(float), mode="valid") < 0.5
    dz = np.where(ok, d, 0.0)
    mean = signal.fftconvolve(dz, kern[::-1, ::-1].astype(float), mode="same") / kern.sum()
    feasible &= g.ys[:, None] > 0
    if not feasible.any():
        raise WorkspaceError(
            f"the {major * 1000:.0f} x {minor * 1000:.0f} mm ellipse fits nowhere in the "
            f"reachable workspace of this five-bar"
        )
    order = np.argsort(np.where(feasible, -mean, np.inf), axis=None)
    tries = 0
    for flat in order[: int(feasible.sum())]:
        tries += 1
        iy, ix = np.unravel_index(flat, g.shape)
        c = np.array([g.xs[ix], g.ys[iy]])
        boundary, interior = ellipse_points(c, a, b)
        if robot.reachable(boundary).all() and robot.reachable(interior).all():
            break
    else:  # pragma: no cover - the erosion already guarantees grid feasibility
        raise WorkspaceError("no ellipse centre passed the exact reachability check")
    q = robot.inverse_kinematics(interior)
    di = fivebar_dexterity_pq(robot.l1, q, interior)
    dc = fivebar_dexterity_pq(robot.l1, robot.inverse_kinematics(c), c)
    return {
        "link_length_m": robot.l1 if robot.l1 == robot.l2 else [robot.l1, robot.l2],
        "ellipse_axes_m": [major, minor],
        "ellipse_center_m": [float(c[0]), float(c[1])],
        "ellipse_mean_dexterity": float(di.mean()),
        "ellipse_center_dexterity": float(dc),
        "ellipse_min_dexterity": float(di.min()),
        "fraction_above_0_8": float(np.mean(di > 0.8)),
        "workspace_area_m2": float(ok.sum() * step * step),
        "workspace_mean_dexterity": float(np.nanmean(d)),
        "grid_step_m": step,
        "candidates_checked": tries,
        "_map": (g, ok, d),
    }


# --- serial 2R --------------------------------------------------------------------------------


def serial2r_map(robot: Serial2R, step: float = 0.004) -> tuple[Grid, Array, Array, Array]:
    """Reachable mask (either elbow branch, within the joint limits), |det J| / (l1 l2) and
    dexterity 1/cond(J) over a grid; NaN outside the reachable set."""
    reach = robot.l1 + robot.l2
    g = grid((-reach, reach), (-reach, reach), step)
    p = g.points
    best_det = np.full(len(p), np.nan)
    best_dex = np.full(len(p), np.nan)
    ok = np.zeros(len(p), bool)
    for elbow in ("up", "down"):
        q = robot.inverse_kinematics(p, check=False, elbow=elbow)
        good = np.all(np.isfinite(q), -1)
        det = np.abs(np.sin(q[:, 1]))  # det J / (l1 l2) is the same on both branches
        best_det = np.where(good, det, best_det)
        dex = dexterity_2x2(np.nan_to_num(np.atleast_3d(robot.jacobian(np.nan_to_num(q)))))
        best_dex = np.where(good, dex, best_dex)
        ok |= good
    return g, ok.reshape(g.shape), best_det.reshape(g.shape), best_dex.reshape(g.shape)


def human_arm_ik(
    p: Array, shoulder: Array, upper_arm: float, forearm: float, elbow_sign: float
) -> tuple[Array, Array]:
    """Shoulder angle alpha and elbow flexion epsilon (radians) of a planar 2-link human arm whose
    hand is at p: the 2R IK of ROBOTS.md section 2 about the shoulder, alpha measured from the
    mount's reference direction (see :func:`rom_coverage`), epsilon = the forearm's rotation
    relative to the upper arm, same sense as alpha. ``elbow_sign`` +1 or -1 picks the branch.
    NaN where the hand is beyond the arm's reach."""
    d = np.asarray(p, float) - np.asarray(shoulder, float)
    r2 = np.sum(d * d, -1)
    c = (r2 - upper_arm**2 - forearm**2) / (2 * upper_arm * forearm)
    ok = np.abs(c) <= 1
    s = elbow_sign * np.sqrt(np.clip(1 - c * c, 0, None))
    eps = np.arctan2(s, np.clip(c, -1, 1))
    alpha = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(forearm * s, upper_arm + forearm * c)
    return np.where(ok, alpha, np.nan), np.where(ok, eps, np.nan)


def _interval_cover(values_deg: Array, lo: float, hi: float) -> tuple[float, float | None, float]:
    """Fraction of the 1-degree bins of [lo, hi] hit by ``values_deg``, and the hit extent."""
    v = values_deg[(values_deg >= lo) & (values_deg <= hi)]
    edges = np.arange(lo, hi + 1e-9, 1.0)
    if len(edges) < 2:
        edges = np.array([lo, hi])
    hist, _ = np.histogram(v, bins=edges)
    if not len(v):
        return 0.0, None, None
    # reported to 0.1 deg (+ 0.0 turns -0.0 into 0.0)
    return float(np.mean(hist > 0)), round(float(v.min()), 1) + 0.0, round(float(v.max()), 1) + 0.0


def rom_coverage(
    robot: Serial2R,
    shoulder: tuple[float, float] | None = None,
    upper_arm: float = UPPER_ARM_M,
    forearm: float = FOREARM_HAND_M,
    step: float = 0.004,
) -> dict:
    """Which clinical ROM rows (:data:`ROM_TABLE`) the patient goes through when the hand moves
    over the robot's reachable set, the arm a planar 2-link chain in the robot plane.

    Angles (right arm; positive counter-clockwise in the robot frame):
    - ``tabletop`` (horizontal plane, patient on the -y side facing +y): alpha from the lateral
      direction +x towards forward +y (horizontal flexion, 90 deg = straight ahead); negative
      alpha is extension behind the frontal line. Abduction/adduction need a vertical plane.
    - ``vertical`` (y up): alpha from the hanging arm (-y) towards +x; positive is flexion when
      the plane is sagittal (+x forward) or abduction when frontal (+x lateral), negative is
      extension or adduction.
    Elbow flexion is epsilon >= 0 (forearm turning the same sense as positive alpha); both IK
    branches are tried and a pose counts when epsilon is within [-5, 150] deg (anatomically
    possible). A row is covered when at least 95 % of its 1-degree bins are reached.
    """
    mount = robot.mount
    shoulder = np.asarray(DEFAULT_SHOULDER_M[mount] if shoulder is None else shoulder, float)
    g, ok, _, _ = serial2r_map(robot, step)
    # grid handle positions, plus circles about the shoulder at the radius of every whole degree
    # of elbow angle: the -5..0 deg band is a sub-millimetre ring at full reach, which a grid
    # would miss
    e = np.radians(np.arange(-5.0, 150.5, 1.0))
    rad = np.sqrt(upper_arm**2 + forearm**2 + 2 * upper_arm * forearm * np.cos(e))
    ang = np.radians(np.arange(0.0, 360.0, 0.5))
    ring = shoulder + (rad[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)).reshape(-1, 2)
    either = robot.reachable(ring) | Serial2R(
        l1=robot.l1, l2=robot.l2, mount=mount, elbow="down" if robot.elbow == "up" else "up",
        joint_min=robot.joint_min, joint_max=robot.joint_max,
    ).reachable(ring)  # fmt: skip
    p = np.concatenate([g.points[ok.ravel()], ring[either]])
    ref = 0.0 if mount == "tabletop" else -np.pi / 2  # reference direction angle
    alphas, epss = [], []
    for sign in (1.0, -1.0):
        al, ep = human_arm_ik(p, shoulder, upper_arm, forearm, sign)
        good = np.isfinite(al) & (ep >= math.radians(-5.0) - 1e-9) & (ep <= math.radians(150.0))
        a = (al[good] - ref + np.pi) % (2 * np.pi) - np.pi
        alphas.append(a)
        epss.append(ep[good])
    alpha = np.degrees(np.concatenate(alphas))
    eps = np.degrees(np.concatenate(epss))
    planes = {"tabletop": {"flexion": +1, "extension": -1}}
    if mount == "vertical":
        planes = {"vertical": {"flexion": +1, "extension": -1, "abduction": +1, "adduction": -1}}
    moves = next(iter(planes.values()))
    rows = []
    for joint, move, lo, hi, text in ROM_TABLE:
        if joint == "shoulder":
            if move not in moves:
                rows.append(_row(joint, move, text, lo, hi, None, "not in this plane"))
                continue
            vals = moves[move] * alpha
        else:
            vals = eps  # elbow flexion is epsilon in [0, 150], extension epsilon in [-5, 0]
        frac, vmin, vmax = _interval_cover(vals, lo, hi)
        ext = None if vmin is None else [vmin, vmax]
        rows.append(_row(joint, move, text, lo, hi, (frac, ext), ""))
    return {
        "mount": mount,
        "robot_links_m": [robot.l1, robot.l2],
        "shoulder_m": shoulder.tolist(),
        "upper_arm_m": upper_arm,
        "forearm_hand_m": forearm,
        "poses": int(len(alpha)),
        "handle_positions": int(len(p)),
        "rom": rows,
        "covered": [f"{r['joint']} {r['movement']}" for r in rows if r["covered"]],
        "_alpha_deg": alpha,
        "_eps_deg": eps,
    }


def _row(joint, move, text, lo, hi, cover, note) -> dict:
    frac, ext = cover if cover is not None else (0.0, None)
    return {
        "joint": joint,
        "movement": move,
        "range_deg": text,
        "required_deg": [lo, hi],
        "reached_deg": ext,
        "fraction": frac,
        "covered": cover is not None and frac >= 0.95,
        "note": note,
    }


def serial2r_summary(robot: Serial2R, step: float = 0.004) -> dict:
    """Reachable area, singular set and the share of the workspace near the elbow singularity."""
    g, ok, det, dex = serial2r_map(robot, step)
    area = float(ok.sum() * step * step)
    r_in, r_out = robot.reach
    return {
        "mount": robot.mount,
        "links_m": [robot.l1, robot.l2],
        "reach_m": [r_in, r_out],
        "reachable_area_m2": area,
        "annulus_area_m2": math.pi * (r_out**2 - r_in**2),
        "singular_radii_m": [r_in, r_out],
        "fraction_near_singular": float(np.mean(det[ok] < 0.1)),
        "mean_dexterity": float(np.nanmean(dex)),
        "_map": (g, ok, det, dex),
    }
