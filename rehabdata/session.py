"""Orchestration of one recorded session and its folder ``DATA/<patient>/<session-id>/``.

:func:`write_session_from_frames` writes a complete session folder from frames produced in
process (a simulator run or synthetic data) through the real writers; :func:`run_session`
(when the control loop is available) runs emulator, control process and recorder process.
"""

from __future__ import annotations

import re
import signal
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.errors import UserError


class SessionExistsError(UserError):
    """The session folder exists already: recordings are never overwritten."""


#: a session id given by hand (the automatic ones are dates and hex): a plain folder name, with
#: no room for an e-mail address or a name with spaces
SESSION_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


def session_folder(data_dir: str | Path, patient_id: str, session_id: str) -> Path:
    """``DATA/<patient>/<session-id>``, refusing an existing folder and a bad patient id."""
    from rehabdata.recorders.manifest import validate_patient_id

    validate_patient_id(patient_id)
    if not SESSION_ID.fullmatch(session_id or ""):
        raise UserError(
            f"session id {session_id!r}: use 1-64 letters, digits, '-' or '_', beginning with a "
            "letter or digit (a plain folder name that names no one)"
        )
    folder = Path(data_dir) / patient_id / session_id
    if folder.exists() or folder.is_symlink():  # (a dangling link too: it cannot be made)
        raise SessionExistsError(
            f"{folder}: session exists already; recordings are never overwritten"
        )
    # a session id names one session in the whole data folder: the catalog and an export
    # know a session by it (another patient's session of the same id was refused there)
    for other in sorted(Path(data_dir).glob(f"*/{session_id}")):
        if other.is_dir():
            raise SessionExistsError(
                f"session id {session_id!r} is taken already, by {other}: give another"
            )
    return folder


def reserve_session_folder(data_dir: str | Path, patient_id: str, session_id: str) -> Path:
    """:func:`session_folder`, made at once (an empty folder) so that it is this run's: two
    runs given the same session id at the same time cannot both pass the check and then write
    into one folder (the second one's failed recorder marked the first one's live session
    interrupted). The recorder is told the folder is reserved (``options["reserved"]``);
    :func:`release_session_folder` removes it if no session began in it."""
    folder = session_folder(data_dir, patient_id, session_id)
    folder.parent.mkdir(parents=True, exist_ok=True)
    try:
        folder.mkdir()
    except FileExistsError:
        raise SessionExistsError(
            f"{folder}: session exists already; recordings are never overwritten"
        ) from None
    return folder


def release_session_folder(folder: Path) -> bool:
    """Remove a reserved session folder in which no session began (it is still empty);
    whether it was removed."""
    try:
        folder.rmdir()  # (only an empty folder: nothing recorded is removed)
    except OSError:
        return False
    return True


def write_session_from_frames(
    data_dir: str | Path,
    patient_id: str,
    frames: np.ndarray | Iterable[np.ndarray],
    events: Iterable[dict[str, Any]],
    cfg: Any = None,
    plan_info: dict[str, Any] | None = None,
    *,
    session_id: str | None = None,
    lerobot: bool = True,
    fsync: bool = False,
    batch: int = 250,
    started_utc: str | None = None,
) -> Path:
    """Write a complete session folder from in-memory frames and events; return the folder.

    ``started_utc`` (ISO 8601 ``...Z``) dates the session (default: now).

    ``frames`` is a :data:`rehabdata.schema.FRAME_DTYPE` array (or an iterable of batches);
    events are dicts with :data:`rehabdata.schema.EVENT_FIELDS` (interleaved by ``t_ns``).
    """
    from rehabdata.config import Config
    from rehabdata.recorders.manifest import new_session_id
    from rehabdata.recorders.session_writer import SessionWriter

    cfg = cfg or Config()
    sid = session_id or new_session_id()
    folder = session_folder(data_dir, patient_id, sid)
    batches = (
        [frames[i : i + batch] for i in range(0, len(frames), batch)]
        if isinstance(frames, np.ndarray)
        else list(frames)
    )
    evs = sorted(events, key=lambda e: int(e.get("t_ns", 0)))
    w = SessionWriter(
        folder,
        session_id=sid,
        patient_id=patient_id,
        cfg=cfg,
        plan=plan_info,
        lerobot=lerobot,
        fsync=fsync,
        started_utc=started_utc,
    )
    j = 0
    for b in batches:
        if len(b) == 0:
            continue
        t_end = int(b["t_ns"][-1])
        while j < len(evs) and int(evs[j].get("t_ns", 0)) <= t_end:
            w.write_event(evs[j])
            j += 1
        w.write_frames(b)
    for ev in evs[j:]:
        w.write_event(ev)
    w.close("complete")
    return folder


# -- a recorded session with separate processes --------------------------------------------------


def frames_for_plan(
    cfg: Any, plan: dict[str, Any], seed: int = 0
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Precomputed frames and events for ``plan`` (``level``, ``seconds``) from the kinematic
    centre-out reach model of :mod:`rehabdata.analysis.reach_sim`: reproducible bit for bit, for
    the test producer :func:`_feeder_main` (sessions come from :func:`sim_control_loop`).
    """
    seconds = float(plan.get("seconds", 60.0))
    level = int(plan.get("level", 0))
    from rehabdata.analysis.reach_sim import session_frames

    trial_s, rest_s = 3.0, 0.4
    n = max(1, int(seconds // (trial_s + rest_s)))
    fs = float(cfg.control.rate_hz)
    return session_frames(n, assist_level=level, seed=seed, fs=fs, trial_s=trial_s, rest_s=rest_s)


def _feeder_main(
    shm_name: str, cfg_dict: dict, plan: dict, seed: int, realtime: bool, hold: Any = None
) -> None:
    """Test producer: pushes precomputed frames (:func:`frames_for_plan`) into the ring like the
    control loop, so crash tests can compare what was recovered with what was produced, bit for
    bit. Sessions themselves are produced by :func:`_sim_control_main`.

    Virtual time waits when the ring is full (it has no deadline); ``realtime`` paces frames at
    the control rate with absolute deadlines and drops (counts) on a full ring, as the loop does.
    """

    from rehabdata.config import config_from_dict
    from rehabdata.ring import LoopPhase, LoopShm

    cfg = config_from_dict(cfg_dict)
    shm = LoopShm.attach(shm_name)
    try:
        frames, events = frames_for_plan(cfg, plan, seed)
        evs = sorted(events, key=lambda e: e["tick"])
        shm.status["phase"] = int(LoopPhase.RUNNING)
        ring = shm.frames
        period = 1.0 / float(cfg.control.rate_hz)
        t_start = time.perf_counter()
        j = 0
        for i in range(len(frames)):
            if shm.stop_requested or shm.estop_requested:
                break
            while j < len(evs) and evs[j]["tick"] <= int(frames["tick"][i]):
                shm.events.push_json(evs[j])
                j += 1
            if realtime:
                wait = t_start + i * period - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            else:
                while ring.available() >= ring.n and not shm.stop_requested:
                    time.sleep(0.001)
            ring.record[0] = frames[i]
            ring.push()
            shm.status["tick"] = int(frames["tick"][i])
            if hold is not None and i == 0:
                hold.set()
        for ev in evs[j:]:
            shm.events.push_json(ev)
        shm.status["phase"] = int(LoopPhase.STOPPED)
    except BaseException as e:
        shm.set_error(f"{type(e).__name__}: {e}")
        shm.status["phase"] = int(LoopPhase.FAILED)
        raise
    finally:
        shm.close()


def plan_dict(plan: dict[str, Any]) -> dict[str, Any]:
    """A ``rehabdata.plan`` plan dict from a ``rehab record`` plan: a plan file's table (with
    ``[[block]]``) as it is, or one block from ``exercise``/``level``/``seconds``."""
    if "block" in plan:
        return {k: v for k, v in plan.items() if k != "file"}
    # one block: the plan's own keys stay on the plan, every other goes into the block, where
    # plan_from_dict checks it (an unknown key, a wrong type: one line naming it)
    top = {k: plan[k] for k in ("name", "description") if k in plan}
    from rehabdata.plan import DEFAULT_LEVEL

    block = {"exercise": "centre_out", "level": DEFAULT_LEVEL}
    block.update((k, v) for k, v in plan.items() if k not in top and k != "file")
    top.setdefault("name", f"{block['exercise']} level {block['level']}")
    return {**top, "block": [block]}


class SimSessionController:
    """The plan runner as the loop's controller, plus the patient's eyes: what the screen shows
    goes to the virtual patient at once (same process, so virtual time stays exact). In virtual
    time it also waits while the ring is nearly full, so the recorder never loses a frame (a
    simulated session has no deadline to keep)."""

    def __init__(self, runner: Any, patient: Any, sim: Any, shm: Any, virtual: bool) -> None:
        self.runner, self.patient, self.sim, self.shm = runner, patient, sim, shm
        self.virtual = virtual
        self._shown: np.ndarray | None = None
        runner.on_screen = self._show

    def _show(self, xy: Any) -> None:
        from rehabdata.drivers.emulator import show_to_patient

        show_to_patient(self.patient, xy, self.sim.t, self)

    def __getattr__(self, name: str) -> Any:  # set_params etc. go to the runner
        return getattr(self.runner, name)

    def step(self, state: Any, dt: float) -> Any:
        if self.virtual:
            ring = self.shm.frames
            while ring.available() > ring.n - 256 and not self.shm.stop_requested:
                time.sleep(0.002)
        return self.runner.step(state, dt)


def sim_control_loop(
    cfg: Any,
    runner: Any,
    patient: Any,
    shm: Any,
    *,
    seed: int = 0,
    realtime: bool = False,
    controller: Callable[[Any], Any] | None = None,
) -> tuple[Any, Any]:
    """The real control stack around a simulated robot: the firmware emulator (physics and
    ``patient``) behind the wire protocol and the board driver, the control loop with the plan
    ``runner`` (or ``controller(sim)``, a wrapper around it) and the safety limiter, writing
    frames into ``shm``. Returns ``(loop, emulator)``; the caller runs ``loop.run()`` and stops
    the emulator.

    Virtual time (default): the emulator steps in lock-step with the loop over the in-process
    ``direct`` transport, as fast as the machine allows. ``realtime``: the emulator runs its own
    1 kHz clock behind a pseudo-terminal and the loop keeps absolute deadlines.
    """
    from rehabdata.drivers.board import BoardDriver
    from rehabdata.drivers.emulator import FirmwareEmulator
    from rehabdata.drivers.physics import RobotSim
    from rehabdata.loop import ControlLoop
    from rehabdata.safety import SafetyLimiter

    q0 = runner.robot.inverse_kinematics(runner.ws.c)
    sim = RobotSim(cfg, patient=patient, seed=seed, q0=q0)
    if realtime:
        emu = FirmwareEmulator(sim, cfg, transport="pty", time_mode="wall", seed=seed)
    else:
        emu = FirmwareEmulator(sim, cfg, transport="direct", time_mode="lockstep", seed=seed)
    url = emu.start()
    try:
        board = BoardDriver(url, cfg) if realtime else BoardDriver(url, cfg, clock=emu)
        loop = ControlLoop(
            cfg,
            board,
            shm=shm,
            controller=controller(sim) if controller else runner,
            limiter=SafetyLimiter(cfg, runner.robot, runner.ws),
            virtual_time=not realtime,
            seconds=runner.expected_duration * 1.5 + 10.0,
            seconds_bound=True,  # (a bound on the plan's run: reaching it is no planned end)
        )
    except BaseException:
        emu.stop()
        raise
    return loop, emu


#: how long the recorder may go on after the control process has ended before it is told to
#: close (it drains what the loop sent well within this; a loop that died sends no more)
LOOP_GONE_S = 2.0


def close_abandoned(
    folder: Path, recorder_exitcode: int | None, control_exitcode: int | None
) -> dict[str, Any]:
    """The session's manifest, closed as interrupted (with both processes' exit codes) when
    its recorder ended without closing it (killed, or failed)."""
    from rehabdata.recorders.manifest import finish_manifest, read_manifest

    manifest = read_manifest(folder)
    if recorder_exitcode != 0 and manifest["status"] == "recording":
        manifest = finish_manifest(
            folder,
            manifest,
            "interrupted",
            {},
            interruption={
                "recorder_exitcode": recorder_exitcode,
                "control_exitcode": control_exitcode,
            },
        )
    return manifest


def _sim_control_main(
    shm_name: str, cfg_dict: dict, plan: dict, seed: int, realtime: bool, patient: Any = None
) -> None:
    """The control process of a simulated session (:func:`sim_control_loop`), frames into the
    shared-memory ring for the recorder process."""
    from rehabdata.config import config_from_dict
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.loop import stop_on_signals
    from rehabdata.plan import PlanRunner, plan_from_dict
    from rehabdata.ring import LoopPhase, LoopShm

    cfg = config_from_dict(cfg_dict)
    shm = LoopShm.attach(shm_name)
    emu = None
    try:
        runner = PlanRunner(cfg, plan_from_dict(plan_dict(plan), "plan"), seed=seed)
        vp = VirtualPatient(patient, seed=seed)
        loop, emu = sim_control_loop(
            cfg, runner, vp, shm, seed=seed, realtime=realtime,
            controller=lambda sim: SimSessionController(runner, vp, sim, shm, not realtime),
        )  # fmt: skip
        stop_on_signals(loop)  # (`rehab record` killed too: the loop stops, torque 0)
        res = loop.run(realtime=realtime)
        if res.error:
            shm.set_error(str(res.error))
    except BaseException as e:
        shm.set_error(f"{type(e).__name__}: {e}")
        shm.status["phase"] = int(LoopPhase.FAILED)
        raise
    finally:
        if emu is not None:
            emu.stop()
        shm.close()


def run_session(
    data_dir: str | Path,
    patient_id: str,
    cfg: Any = None,
    plan: dict[str, Any] | None = None,
    *,
    session_id: str | None = None,
    realtime: bool = False,
    seed: int = 0,
    options: dict[str, Any] | None = None,
    progress: Any = None,
    patient: Any = None,
) -> dict[str, Any]:
    """Record one simulated session: the control process (:func:`_sim_control_main`: emulator,
    board driver, control loop, plan runner, limiter) writes frames into the shared-memory ring
    and the recorder process writes the folder. ``patient``: a VirtualPatient preset name or
    parameters (default healthy).

    Returns the final manifest. If the recorder dies, the manifest is marked ``interrupted``.
    """
    import multiprocessing as mp

    from rehabdata.config import Config
    from rehabdata.recorders.manifest import new_session_id
    from rehabdata.recorders.process import recorder_main
    from rehabdata.ring import STOP, LoopShm

    cfg = cfg or Config()
    plan = dict(plan or {})
    sid = session_id or new_session_id()
    folder = reserve_session_folder(data_dir, patient_id, sid)
    options = {**(options or {}), "reserved": True}
    try:
        ctx = mp.get_context("spawn")
        shm = LoopShm.create(int(cfg.control.ring_frames))
        stop = ctx.Event()  # the recorder closes once the rings are empty
        cut = ctx.Event()  # set on Ctrl-C or SIGTERM: the recorder closes the session cut short
    except BaseException:  # (/dev/shm full, say: the empty folder would block a retry)
        release_session_folder(folder)
        raise
    # Ctrl-C and SIGTERM (rehabdata.cli) stop the loop and let the recorder close the session;
    # a second one leaves at once (the processes then close on their own: rt.watch_parent)
    signals = [0]

    def on_signal(signum: int, frame: Any) -> None:
        signals[0] += 1
        if signals[0] > 1:
            raise KeyboardInterrupt

    prev = {}
    if threading.current_thread() is threading.main_thread():
        from rehabdata.rt import hangup_is_ours

        sigs = [signal.SIGINT, signal.SIGTERM] + ([signal.SIGHUP] if hangup_is_ours() else [])
        prev = {sig: signal.signal(sig, on_signal) for sig in sigs}
    feeder = None
    try:
        rec = ctx.Process(
            target=recorder_main,
            args=(shm.name, str(folder), sid, patient_id, cfg.to_dict(), plan, options, stop),
            kwargs={"cut": cut},
            name="rehab-recorder",
        )
        rec.start()
        while not (folder / "manifest.json").exists() and rec.is_alive():
            time.sleep(0.01)
        if not signals[0]:
            feeder = ctx.Process(
                target=_sim_control_main,
                args=(shm.name, cfg.to_dict(), plan, seed, realtime, patient),
                name="rehab-control",
            )
            feeder.start()
        else:
            cut.set()
            stop.set()  # stopped before the loop started: the recorder closes the session
        gone_at = None
        while (feeder is not None and feeder.is_alive()) or rec.is_alive():
            if signals[0]:  # (the loop may have seen the signal first: cut all the same)
                cut.set()  # (first: the recorder reads it once the loop has stopped)
                if not shm.control[STOP]:
                    shm.request_stop()
            if progress is not None:
                progress(int(shm.status["tick"]))
            if feeder is not None and feeder.is_alive() and not rec.is_alive():
                shm.request_stop()  # no recorder: stop the robot
            if (feeder is None or not feeder.is_alive()) and rec.is_alive():
                gone_at = gone_at or time.monotonic()  # the loop has ended, or died:
                if time.monotonic() - gone_at > LOOP_GONE_S:  # what it sent is drained by now
                    stop.set()
            time.sleep(0.05)
        if feeder is not None:
            feeder.join()
        rec.join()
    finally:
        for sig, handler in prev.items():
            signal.signal(sig, handler)
        shm.close()
        shm.unlink()
        # (no manifest: the recorder never began the session; its reserved folder goes)
        released = not (folder / "manifest.json").exists() and release_session_folder(folder)
    if released:
        if signals[0]:
            raise KeyboardInterrupt
        raise UserError(
            f"{folder}: the recorder failed before the session began (exit code "
            f"{rec.exitcode}); nothing was recorded"
        )
    manifest = close_abandoned(folder, rec.exitcode, feeder.exitcode if feeder else None)
    if signals[0]:  # cut short by the user: the command says so (the session, closed by the
        # recorder, says so where the signal came before it closed: `cut`)
        raise KeyboardInterrupt
    return manifest
