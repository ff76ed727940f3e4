"""Scores: z-scores, one-sided task score, assisted/unassisted split, dose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rehabdata.analysis import reach_sim
from rehabdata.analysis.scores import SCORED, ReferenceCohort, analyze_trials, dose, score_trial


def test_one_sided_task_score():
    coh = ReferenceCohort({k: {"mean": 1.0, "sd": 0.5, "n": 10} for k in SCORED})
    at_mean = dict.fromkeys(SCORED, 1.0)
    assert score_trial(at_mean, coh)[1] == 0.0
    worse = dict(at_mean, path_length_ratio=2.0)  # z = +2 on one of 10 metrics
    assert score_trial(worse, coh)[1] == pytest.approx(math.sqrt(4 / 10))
    better = dict(at_mean, path_length_ratio=0.0)  # better than the cohort: clipped to 0
    assert score_trial(better, coh)[1] == 0.0
    assert coh.z("sparc", 0.5) == pytest.approx(1.0)  # lower SPARC is worse


def test_a_fragmented_reach_scores_worse_against_the_shipped_cohort():
    """Every healthy reach of the shipped cohort has one speed peak (SD 0): the z-score of the
    peak count was nan, and a reach in six pieces scored as well as a smooth one."""
    from rehabdata.analysis.scores import MIN_SD, default_cohort

    coh = default_cohort()
    assert coh.stats["n_speed_peaks"]["sd"] == 0.0  # (what made it nan)
    floor = MIN_SD["n_speed_peaks"]
    assert coh.z("n_speed_peaks", 1.0) == 0.0
    assert coh.z("n_speed_peaks", 2.0) == pytest.approx(1.0 / floor)
    base = {k: v["mean"] for k, v in coh.stats.items()}
    scores = [score_trial(dict(base, n_speed_peaks=n), coh)[1] for n in (1, 2, 6)]
    assert scores[0] == 0.0 < scores[1] < scores[2]


def test_a_trial_interrupted_by_a_pause_or_a_fault_is_not_scored():
    """A pause (PAUSE to RESUME) or a fault in a trial holds the plan's clock with the torque
    off: a 5 s pause mid-reach read as a 5.8 s movement and a score of 175. Such a trial gets no
    metrics and no score, and its held frames are not active time; a fault of one frame (a
    blip, under MAX_BRIDGED_GAP_S) interrupts nothing."""
    from types import SimpleNamespace

    import numpy as np

    from rehabdata.analysis.scores import analyze_session

    fs = 250.0
    fr, ev = reach_sim.session_frames(4, impairment=0.3, seed=12)

    def run(frames, events):
        s = SimpleNamespace(frames=frames, events=events, meta={"rate_hz": fs})
        return analyze_session(s)

    clean = run(fr, ev)["trials"]
    held = fr.copy()
    t1 = np.flatnonzero(held["trial_index"] == 1)
    held["fault_flags"][t1[100:130]] = 1  # a 120 ms fault mid-reach
    t3 = np.flatnonzero(held["trial_index"] == 3)
    held["fault_flags"][t3[100]] = 2  # a blip
    t2 = np.flatnonzero(held["trial_index"] == 2)
    pause = [
        {"t_ns": int(held["t_ns"][t2[90]]), "kind": "PAUSE", "trial_index": -1, "data": {}},
        {"t_ns": int(held["t_ns"][t2[190]]), "kind": "RESUME", "trial_index": -1, "data": {}},
    ]
    got = run(held, ev + pause)
    trials = got["trials"]
    assert [t["interrupted"] for t in trials] == [False, True, True, False]
    for k in (1, 2):
        assert math.isnan(trials[k]["score"]) and trials[k]["moved"] is None
        assert all(math.isnan(trials[k]["metrics"][n]) for n in SCORED)
    assert trials[1]["duration_s"] == pytest.approx(clean[1]["duration_s"] - 30 / fs)
    assert trials[2]["duration_s"] == pytest.approx(clean[2]["duration_s"] - 100 / fs)
    for k in (0, 3):
        assert trials[k]["score"] == pytest.approx(clean[k]["score"])
    assert trials[3]["duration_s"] == pytest.approx(clean[3]["duration_s"] - 1 / fs)
    un = got["summary"]["unassisted"]
    assert un["n_interrupted"] == 2 and un["n_scored"] == 2


def test_healthy_cohort_scores_near_zero_and_split_by_assistance():
    fr, _ = reach_sim.session_frames(16, impairment=0.0, seed=999)
    healthy = analyze_trials(fr, 250.0)
    assert all(not t["assisted"] for t in healthy)
    fr, _ = reach_sim.session_frames(8, impairment=0.5, assist_level=2, seed=5)
    assisted = analyze_trials(fr, 250.0)
    assert all(t["assisted"] and t["assist_level"] == 2 for t in assisted)
    med = sorted(t["score"] for t in healthy)[8]
    assert med < sorted(t["score"] for t in assisted)[4]
    assert med < 1.5
    d = dose(healthy)
    assert d["repetitions"] == 16 and d["active_minutes"] == pytest.approx(16 * 3 / 60)


def test_frames_the_recording_lacks_are_filled_in_or_the_trial_is_left_unscored():
    """A skipped deadline leaves one frame out (the step of t_ns is two periods): the trial is
    analysed on the uniform grid as if the frame were there (linear in time), so its metrics
    are those of the whole recording. A gap longer than MAX_BRIDGED_GAP_S leaves that trial's
    metrics nan, and only that trial's."""
    import numpy as np

    from rehabdata.analysis import metrics as m
    from rehabdata.analysis.scores import MAX_BRIDGED_GAP_S

    fs = 250.0
    fr, _ = reach_sim.session_frames(6, impairment=0.3, seed=11)
    full = analyze_trials(fr, fs)
    # in every trial, the frame at its peak speed is lost (the worst place for it)
    drop = []
    for k in np.unique(fr["trial_index"][fr["trial_index"] >= 0]):
        idx = np.flatnonzero(fr["trial_index"] == k)
        v = m.speed(m.velocity(fr["hand_pos"][idx], fs, None))
        drop.append(int(idx[int(np.argmax(v))]))
    keep = np.ones(len(fr), bool)
    keep[drop] = False
    thin = analyze_trials(fr[keep], fs)
    assert [t["frames_filled"] for t in thin] == [1] * len(full)
    assert all(t["frames_filled"] == 0 and t["longest_gap_s"] < 1.5 / fs for t in full)
    for a, b in zip(full, thin, strict=True):
        assert b["longest_gap_s"] == pytest.approx(2 / fs, rel=1e-3)
        ma, mb = a["metrics"], b["metrics"]
        assert mb["peak_speed"] == pytest.approx(ma["peak_speed"], rel=0.01)
        assert mb["movement_time"] == pytest.approx(ma["movement_time"], abs=2 / fs)
        assert mb["sparc"] == pytest.approx(ma["sparc"], abs=0.02)
        assert mb["ldlj"] == pytest.approx(ma["ldlj"], abs=0.1)
        assert b["score"] == pytest.approx(a["score"], abs=0.1)
        assert b["duration_s"] == pytest.approx(a["duration_s"])
    # 0.2 s lost in the middle of the third trial's reach
    idx = np.flatnonzero(fr["trial_index"] == 2)
    lost = idx[len(idx) // 4 : len(idx) // 4 + 50]
    keep = np.ones(len(fr), bool)
    keep[lost] = False
    gap = analyze_trials(fr[keep], fs)
    assert gap[2]["longest_gap_s"] > MAX_BRIDGED_GAP_S
    assert all(math.isnan(gap[2]["metrics"][k]) for k in SCORED)
    assert math.isnan(gap[2]["score"])
    for a, b in zip(full, gap, strict=True):
        if b["trial_index"] != 2:
            assert b["score"] == a["score"] and b["frames_filled"] == 0


def test_a_movement_too_short_for_smoothness_gets_none_and_summaries_count_scored_trials():
    """SPARC of 3-5 samples keeps one or two spectral bins: 0 or -1.0, smoother than a perfect
    minimum-jerk reach (-1.40). Below MIN_SMOOTHNESS_S no smoothness is given."""
    import numpy as np

    from rehabdata.analysis import metrics as m
    from rehabdata.analysis.scores import MIN_SMOOTHNESS_S, summarise, trial_metrics

    fs = 250.0
    assert m.sparc(np.array([0.0, 0.3, 0.3, 0.0]), fs) > -1.40243  # the artefact itself

    def reach(move_s: float):
        t = np.arange(0, move_s + 1.0, 1 / fs)
        s = np.clip((t - 0.3) / move_s, 0, 1)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5
        return trial_metrics(t, np.c_[0.02 * s, np.zeros_like(t)], [0.02, 0.0], fc=1e9)

    short, long = reach(0.016), reach(0.9)  # 4 samples; a normal reach
    assert math.isnan(short["sparc"]) and math.isnan(short["ldlj"])
    assert math.isfinite(short["peak_speed"])
    assert math.isfinite(long["sparc"]) and long["sparc"] < -1.3 and MIN_SMOOTHNESS_S < 0.9
    rows = [{"metrics": {"x": 1.0}, "score": 2.0}, {"metrics": {"x": 3.0}, "score": math.nan}]
    s = summarise(rows)
    assert s["n_trials"] == 2 and s["n_scored"] == 1 and s["score"] == 2.0


def test_a_trial_in_which_the_hand_stayed_still_has_no_movement_and_no_score():
    """The patient holds still through one trial (encoder-like noise of 0.05 mm): no movement,
    no score, counted apart; the other trials are as before. It once scored 13 457."""
    import numpy as np

    from rehabdata.analysis.scores import summarise

    fs = 250.0
    fr, _ = reach_sim.session_frames(5, impairment=0.3, seed=4)
    before = analyze_trials(fr, fs)
    idx = np.flatnonzero(fr["trial_index"] == 2)
    rng = np.random.default_rng(0)
    still = fr.copy()
    hold = fr["hand_pos"][idx[0]].astype(float)
    still["hand_pos"][idx] = hold + rng.normal(0, 5e-5, (idx.size, 2))
    after = analyze_trials(still, fs)
    t = after[2]
    assert t["moved"] is False and math.isnan(t["score"])
    assert all(math.isnan(t["metrics"][k]) for k in SCORED)
    for a, b in zip(before, after, strict=True):
        if b["trial_index"] != 2:
            assert b["moved"] is True and b["score"] == a["score"]
    s = summarise(after)
    assert s["n_trials"] == 5 and s["n_scored"] == 4 and s["n_no_movement"] == 1
    # positions lost (NaN) in another trial: whether the hand moved there is not known
    lost = still.copy()
    lost["hand_pos"][np.flatnonzero(fr["trial_index"] == 3)[40]] = np.nan
    t3 = analyze_trials(lost, fs)[3]
    assert t3["moved"] is None and math.isnan(t3["score"])
    assert summarise(analyze_trials(lost, fs))["n_no_movement"] == 1
    assert s["score"] == pytest.approx(
        float(np.median([b["score"] for b in before if b["trial_index"] != 2]))
    )


def test_a_reach_aborted_and_pulled_back_has_no_path_length_ratio():
    """4 cm toward a 14 cm target and back: the chord from onset to final offset is ~0, and the
    ratio of the path (8 cm) to it was 1704 (a score of 28 390). Below the start zone's size
    (1.4 cm) there is no ratio; the trial is scored on the rest, its endpoint error first. A
    reach pulled back 2 cm of its 4 keeps its ratio (a 6 cm path over a 2 cm chord: 3)."""
    import numpy as np

    from rehabdata.analysis.scores import default_cohort, trial_metrics

    fs = 250.0
    t = np.arange(0, 3, 1 / fs)
    start, target = np.array([0.0, 0.3]), np.array([0.0, 0.44])

    def mj(t0: float, d: float) -> np.ndarray:
        s = np.clip((t - t0) / d, 0, 1)
        return 10 * s**3 - 15 * s**4 + 6 * s**5

    def trial(back: float) -> dict:
        y = 0.04 * mj(0.5, 0.6) - back * 0.04 * mj(1.2, 0.6)
        return trial_metrics(t, np.c_[0 * t, 0.3 + y], target, start=start, fs=fs)

    aborted, half = trial(1.0), trial(0.5)
    assert math.isnan(aborted["path_length_ratio"])
    assert aborted["endpoint_error"] == pytest.approx(0.14, abs=1e-3)
    z, score = score_trial(aborted, default_cohort())
    assert math.isnan(z["path_length_ratio"])
    assert z["endpoint_error"] > 10 and math.isfinite(score) and score < 100
    # path 4 + 2 cm over the 2 cm chord (filtered: within a few %)
    assert half["path_length_ratio"] == pytest.approx(3.0, rel=0.03)


def test_success_is_unknown_where_the_events_give_no_result(tmp_path):
    """A session loaded from its LeRobot dataset alone has the trials' boundaries but not their
    results (no SUCCESS events, no TRIAL_END result): its trials' success is unknown (NaN), not
    0 for every trial. From the MCAP, each trial has the result its events give."""
    from rehabdata.analysis.demo_data import write_demo_dataset
    from rehabdata.analysis.scores import analyze_session
    from rehabdata.datasets.loaders import load_session, load_session_lerobot

    (folder,) = write_demo_dataset(tmp_path, patients=("P001",), sessions=1, seconds=30.0)
    full = load_session(folder)
    ends = full.events[full.events["kind"] == "TRIAL_END"]
    reached = {int(e["trial_index"]) for _, e in ends.iterrows() if e["data"]["success"]}
    assert 0 < len(reached) < len(ends)  # (the demo's 80 %: some of each)
    trials = analyze_session(full)["trials"]
    assert trials and all(
        t["metrics"]["success"] == float(t["trial_index"] in reached) for t in trials
    )
    lerobot_only = analyze_session(load_session_lerobot(folder))["trials"]
    assert len(lerobot_only) == len(trials)
    assert all(math.isnan(t["metrics"]["success"]) for t in lerobot_only)


def test_a_window_that_ends_while_the_hand_moves_has_no_filter_edge():
    """A slow patient's trial cut at the end of its hold while the hand still moves: the
    positions are filtered with the way back that follows, so the speed in the window is the
    hand's to its last sample. For a minimum-jerk reach (0.14 m in 2.4 s, after 0.6 s) cut at
    2.5 s, SPARC and LDLJ are those of the analytic speed over the same samples (LDLJ -3.44;
    the window filtered alone gave -9.68)."""
    import numpy as np

    from rehabdata.analysis import metrics as m
    from rehabdata.exercises.library import EXERCISES
    from rehabdata.schema import FRAME_DTYPE, Phase

    fs, dur, t0, d = 250.0, 2.4, 0.6, 0.14
    t = np.arange(0.0, 5.0, 1 / fs)
    tau = np.clip((t - t0) / dur, 0.0, 1.0)
    fr = np.zeros(t.size, FRAME_DTYPE)
    fr["t_ns"] = np.round(t * 1e9).astype(np.int64)
    fr["trial_index"] = 0
    fr["exercise_id"] = EXERCISES["centre_out"]
    fr["assist_level"] = 3
    fr["phase"] = np.where(t < 2.5, int(Phase.MOVEMENT), int(Phase.RETURN))
    fr["hand_pos"][:, 0] = d * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    fr["target_pos"][:, 0] = d
    (trial,) = analyze_trials(fr, fs, targets={0: [d, 0.0]}, starts={0: [0.0, 0.0]})
    met = trial["metrics"]
    on = round(met["reaction_time"] * fs)
    off = on + round(met["movement_time"] * fs)
    assert off / fs <= 2.5 and met["movement_time"] < dur  # (cut while moving)
    v = d / dur * (30 * tau**2 - 60 * tau**3 + 30 * tau**4)  # the analytic speed
    assert met["ldlj"] == pytest.approx(m.ldlj(v[on:off], fs), abs=0.05)
    assert met["sparc"] == pytest.approx(m.sparc(v[on:off], fs), abs=0.02)
    assert met["peak_speed"] == pytest.approx(v[on:off].max(), rel=0.01)


def test_without_a_force_sensor_the_patients_force_is_unknown_not_zero(tmp_path):
    """The five-bar prototype has no handle force sensor (robot.has_force_sensor false): its
    frames hold 0 N for the patient's force. The force metrics of such a session are NaN,
    and its dashboard page draws no patient force and says why; with the sensor, both are
    there."""
    import json

    from rehabdata.analysis import dashboard as D
    from rehabdata.analysis.demo_data import write_demo_dataset
    from rehabdata.analysis.scores import analyze_session
    from rehabdata.datasets.loaders import load_session

    (folder,) = write_demo_dataset(
        tmp_path / "data", patients=("P001",), sessions=1, seconds=20.0, lerobot=False
    )
    keys = ("interaction_force_mean", "interaction_force_peak", "assistance_fraction")

    def force_metrics():
        trials = analyze_session(load_session(folder))["trials"]
        return [t["metrics"][k] for t in trials for k in keys]

    with_sensor = force_metrics()
    assert with_sensor and all(math.isfinite(v) for v in with_sensor[:2])
    site = tmp_path / "site"
    D.build(tmp_path / "data", site)
    page = next((site / "sessions").glob("*.html")).read_text()
    assert "Patient force (N)" in page and "no force sensor" not in page
    m = json.loads((folder / "manifest.json").read_text())
    m["robot"]["has_force_sensor"] = False
    (folder / "manifest.json").write_text(json.dumps(m))
    assert all(math.isnan(v) for v in force_metrics())
    D.build(tmp_path / "data", tmp_path / "site2")
    page = next((tmp_path / "site2" / "sessions").glob("*.html")).read_text()
    assert "Patient force (N)" not in page and "no force sensor" in page


def test_a_robot_that_resists_the_hand_is_not_taking_over():
    """Active movement index (Colombo 2005): the share of the path covered without the robot
    taking over. A robot pushing the hand along its path drives it; one pushing against it (a
    patient ahead of the reference, a wall) does not: counting any force over 1 N as taking
    over read a healthy patient at level 1 as 0.09 active and a passive one as 0.42."""
    import numpy as np

    from rehabdata.analysis.scores import trial_metrics

    fs = 250.0
    t = np.arange(int(1.5 * fs)) / fs
    tau = np.clip((t - 0.2) / 1.0, 0.0, 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5  # a minimum-jerk reach of 0.14 m along x
    start, target = np.array([0.0, 0.35]), np.array([0.14, 0.35])
    pos = start + s[:, None] * (target - start)
    along = np.tile([3.0, 0.0], (t.size, 1))  # 3 N towards the target throughout
    half = along.copy()
    x = pos[:, 0] - start[0]
    half[x > 0.07] *= -1  # resisting over the second half of the path

    def ami(force):
        out = trial_metrics(t, pos, target, start=start, fs=fs, robot_force=force)
        return out["active_movement_index"]

    assert ami(along) == pytest.approx(0.0, abs=0.01)
    assert ami(-along) == pytest.approx(1.0, abs=0.01)
    # by the path: the share of it covered beyond x = 0.07 m, where the robot resisted
    assert ami(half) == pytest.approx(0.5, abs=0.02)
    assert ami(np.zeros_like(along)) == 1.0


def test_a_trial_whose_start_is_its_target_gives_no_reach_metrics_not_an_error():
    """No start-target line: its deviation raised, and one such trial stopped the analysis of
    the whole session."""
    from rehabdata.analysis.scores import trial_metrics

    fs = 250.0
    t = np.arange(0, 2.0, 1 / fs)
    s = np.clip((t - 0.3) / 0.9, 0, 1)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    pos = np.c_[0.1 * np.sin(np.pi * s), np.zeros_like(t)]  # out 10 cm and back
    out = trial_metrics(t, pos, pos[0], fs=fs)
    assert math.isnan(out["max_perpendicular_deviation"]) and math.isnan(out["sparc"])
    assert math.isfinite(out["reaction_time"])  # (what needs no target line is still given)
