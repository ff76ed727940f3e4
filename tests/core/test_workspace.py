"""Workspace analysis against closed forms, exact reachability and local optimality."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rehabdata import workspace as ws
from rehabdata.kinematics import FiveBar, Serial2R

_SCRIPT = Path(sys.executable).parent / "rehab"
REHAB = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "rehabdata"]
RNG = np.random.default_rng(7)


def test_dexterity_2x2_matches_svd():
    m = RNG.normal(size=(500, 2, 2))
    s = np.linalg.svd(m, compute_uv=False)
    np.testing.assert_allclose(ws.dexterity_2x2(m), s[:, 1] / s[:, 0], rtol=1e-10)
    assert ws.dexterity_2x2(np.zeros((1, 2, 2)))[0] == 0.0


@pytest.mark.parametrize("ratio", [0.5, 1.0, 1.4])
def test_radial_dexterity_closed_form(ratio):
    """Symmetric legs: dexterity = min(tan d, cot d), cos d = (r^2 + l2^2 - l1^2) / (2 r l2)."""
    l1, l2 = ws.link_lengths(ratio, 0.6)
    assert l1 + l2 == pytest.approx(0.6) and l1 / l2 == pytest.approx(ratio)
    r = np.linspace(0.01, 0.599, 400)
    d, gamma = ws.fivebar_radial(float(l1), float(l2), r)
    ok = np.isfinite(d)
    dd = np.arccos(np.clip((r**2 + l2**2 - l1**2) / (2 * r * l2), -1, 1))
    with np.errstate(divide="ignore"):
        np.testing.assert_allclose(d[ok], np.minimum(np.tan(dd), 1 / np.tan(dd))[ok], atol=1e-9)
    np.testing.assert_allclose(
        r[ok] ** 2, l1**2 + l2**2 - 2 * l1 * l2 * np.cos(gamma[ok]), rtol=1e-9
    )
    if ratio > 1:  # working branch only: outside the type II circle
        assert np.all(r[ok] ** 2 >= l1**2 - l2**2 - 1e-12)
        assert not ok[r**2 < l1**2 - l2**2 - 1e-6].any()


def test_radial_dexterity_agrees_with_the_robot_model():
    fb = FiveBar()
    p = np.stack([np.zeros(50), np.linspace(0.16, 0.57, 50)], -1)
    d, _ = ws.fivebar_radial(0.3, 0.3, p[:, 1])
    np.testing.assert_allclose(d, fb.dexterity(fb.inverse_kinematics(p)), atol=1e-12)


def test_ratio_sweep_global_dexterity_by_quadrature():
    s = ws.ratio_sweep()
    assert s["ratios"][0] == pytest.approx(0.4) and s["ratios"][-1] == pytest.approx(1.6)
    i = s["ratios"].index(1.0)
    # ratio 1, stops 30..150 deg: r in [2L sin 15, 2L sin 75]; dexterity min(tan d, cot d) with
    # cos d = r / (2 L): mean over r by an independent fine quadrature
    lo, hi = 0.6 * math.sin(math.radians(15)), 0.6 * math.sin(math.radians(75))
    r = np.linspace(lo, hi, 200_001)
    dd = np.arccos(r / 0.6)
    expect = np.trapezoid(np.minimum(np.tan(dd), 1 / np.tan(dd)), r) / (hi - lo)
    assert s["global_dexterity"][i] == pytest.approx(expect, abs=2e-3)
    assert s["best_global_dexterity"] == max(s["global_dexterity"])
    assert s["best_ratio"] == s["ratios"][int(np.argmax(s["global_dexterity"]))]


def test_ellipse_placement_is_feasible_and_locally_optimal():
    fb = FiveBar()
    res = ws.place_ellipse(fb)
    cx, cy = res["ellipse_center_m"]
    a, b = 0.3, 0.14
    assert cy > 0
    assert abs(cx) < 0.005  # the workspace is symmetric about the y axis
    t = RNG.uniform(0, 2 * np.pi, 5000)
    s = np.sqrt(RNG.uniform(0, 1, 5000))
    pts = np.stack([cx + a * s * np.cos(t), cy + b * s * np.sin(t)], -1)  # uniform in area
    edge = np.stack([cx + a * np.cos(t), cy + b * np.sin(t)], -1)
    assert fb.reachable(edge).all() and fb.reachable(pts).all()
    mc = fb.dexterity(fb.inverse_kinematics(pts))
    assert res["ellipse_mean_dexterity"] == pytest.approx(mc.mean(), abs=0.01)
    assert res["fraction_above_0_8"] == pytest.approx(np.mean(mc > 0.8), abs=0.03)
    assert res["ellipse_center_dexterity"] == pytest.approx(
        float(fb.dexterity(fb.inverse_kinematics([cx, cy]))), abs=1e-9
    )

    def mean_at(c):
        q = fb.inverse_kinematics(pts - [cx, cy] + c, check=False)
        if np.isnan(q).any():
            return -1.0  # infeasible
        return float(fb.dexterity(q).mean())

    base = mean_at(np.array([cx, cy]))
    for dx, dy in ((0.01, 0), (-0.01, 0), (0, 0.01), (0, -0.01)):
        assert mean_at(np.array([cx + dx, cy + dy])) <= base + 2e-3


def test_ellipse_that_cannot_fit_is_a_user_error():
    with pytest.raises(ws.WorkspaceError):
        ws.place_ellipse(FiveBar(l1=0.15, l2=0.15))


def test_human_arm_ik_round_trip():
    s = np.array([0.05, -0.3])
    p = s + RNG.uniform(-0.6, 0.6, (3000, 2))
    for sign in (1.0, -1.0):
        al, ep = ws.human_arm_ik(p, s, 0.33, 0.35, sign)
        ok = np.isfinite(al)
        assert np.all(np.sign(ep[ok]) >= 0) if sign > 0 else np.all(ep[ok] <= 0)
        hand = s + np.stack(
            [
                0.33 * np.cos(al) + 0.35 * np.cos(al + ep),
                0.33 * np.sin(al) + 0.35 * np.sin(al + ep),
            ],
            -1,
        )
        np.testing.assert_allclose(hand[ok], p[ok], atol=1e-9)
        d = np.linalg.norm(p - s, axis=1)
        np.testing.assert_array_equal(ok, (d <= 0.68) & (d >= 0.02))


def test_rom_coverage_planes_and_a_covering_case():
    table = ws.rom_coverage(Serial2R(mount="tabletop"))
    rows = {(r["joint"], r["movement"]): r for r in table["rom"]}
    assert rows[("shoulder", "abduction")]["note"] == "not in this plane"
    assert not rows[("shoulder", "abduction")]["covered"]
    # a large robot around the shoulder lets the hand go everywhere within the arm's reach:
    # every row but the vertical-plane-only ones is covered
    big = ws.rom_coverage(Serial2R(l1=0.45, l2=0.45, mount="vertical"), shoulder=(0.0, 0.0))
    for r in big["rom"]:
        if r["joint"] == "shoulder" and r["movement"] in ("extension", "adduction"):
            continue  # the joint limit theta1 in [0, 180] deg keeps the hand mostly above
        assert r["covered"], r
    for r in big["rom"]:
        assert 0.0 <= r["fraction"] <= 1.0


def test_serial2r_summary_reach():
    s = ws.serial2r_summary(Serial2R())
    assert s["reach_m"] == [0.0, 0.4]
    # theta1 in [0, pi] covers at least the upper half disc, at most the whole disc
    assert math.pi * 0.16 / 2 * 0.98 < s["reachable_area_m2"] < math.pi * 0.16


def _cli(*args):
    res = subprocess.run([*REHAB, *args], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res


def test_cli_fivebar_json_keys(tmp_path):
    sweep = json.loads(_cli("workspace", "fivebar", "--ratio-sweep", "--json").stdout)
    for k in ("ratios", "global_dexterity", "best_ratio", "best_global_dexterity"):
        assert k in sweep
    assert len(sweep["ratios"]) == len(sweep["global_dexterity"])
    out = tmp_path / "figs"
    res = _cli("workspace", "fivebar", "--ellipse", "--json", "--out", str(out))
    ell = json.loads(res.stdout)
    for k in (
        "link_length_m",
        "ellipse_center_m",
        "ellipse_mean_dexterity",
        "ellipse_center_dexterity",
        "fraction_above_0_8",
    ):
        assert k in ell
    assert ell["link_length_m"] == 0.3 and len(ell["ellipse_center_m"]) == 2
    for f in ell["figures"]:
        assert Path(f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_serial2r_table(tmp_path):
    res = _cli("workspace", "serial2r", "--mount", "vertical", "--shoulder", "0", "-0.2")
    assert "shoulder" in res.stdout and "abduction" in res.stdout


def test_a_shoulder_from_which_the_hand_reaches_no_point_of_the_workspace_is_refused():
    """A shoulder 100 m away (or an arm too short to reach the robot) is a typing mistake,
    not a finding that every range of motion is 0 % covered: one line naming what to check."""
    from rehabdata.cli import main

    for extra in (["--shoulder", "100", "100"], ["--upper-arm", "0.01", "--forearm", "0.01"]):
        res = subprocess.run(
            [*REHAB, "workspace", "serial2r", *extra],
            capture_output=True, text=True,
        )  # fmt: skip
        assert res.returncode == 2 and res.stdout == "", res
        assert res.stderr.count("\n") == 1 and "reaches no point" in res.stderr, res.stderr
    assert main(["workspace", "serial2r", "--shoulder", "0", "-0.3", "--json"]) == 0
