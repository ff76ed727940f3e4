"""The session app's backend: runs real sessions and turns the recorder's live feed into what
the page shows (:mod:`rehabdata.app.server` calls it).

A session is the same set of processes and files as a recording: the firmware emulator over a
pseudo-terminal in wall-clock time (``--sim``; the virtual patient sees what the screen shows),
the control process (:func:`rehabdata.loop.start_control_process`, controller
:func:`rehabdata.app.controller.app_controller`) and the recorder process
(:func:`rehabdata.recorders.process.recorder_main`) writing ``DATA/<patient>/<session-id>/``.

Live frames come from the recorder side only: the recorder's :class:`~rehabdata.recorders.
app_tap.AppTap` puts every event and the newest frame (<= 60 Hz) on a queue that a monitor
thread here reads. What the robot's state is (connected, zeroed, faults, link quality) comes
from the loop's status block. Commands go back through the shared control block: STOP is the
e-stop flag the loop polls every tick (zero torque at once), pause/resume the pause flag, and a
preset change a message in the command ring (the parameter mailbox).

Closing the page changes nothing here: the session belongs to this process, not to a page.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import multiprocessing as mp
import queue as queue_mod
import random
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata import rt
from rehabdata.app import patient as pfiles
from rehabdata.app.controller import check_preset
from rehabdata.config import Config
from rehabdata.control import level_params
from rehabdata.errors import MAX_TEXT_FILE_BYTES, UserError
from rehabdata.exercises import LEVELS, TASKS, generate, user_workspace
from rehabdata.kinematics import robot_from_config
from rehabdata.plan import PlanRunner, plan_from_dict, read_plan_file
from rehabdata.schema import Fault

EXERCISE_LABELS = {
    "centre_out": "Reaching out and back",
    "circle": "Drawing a circle",
    "square": "Drawing a square",
    "figure_eight": "Drawing a figure eight",
    "free": "Free exploration",
    "tracking": "Following the target",
    "game": "Target game",
}
LEVEL_LABELS = {
    1: "the robot guides your hand",
    2: "guiding walls",
    3: "on your own",
    4: "on your own, with small pushes",
}
PRAISE = ("Well done!", "Great reach!", "You got it!", "Nice and steady!", "Excellent!")

DEFAULT_PLAN = """\
# Today's session (edit in the specialist tab)
name = "Reaching practice"
spasm_damping = true

[[block]]
exercise = "centre_out"
level = 2
repetitions = 8
"""


def _clean(x: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy -> Python."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.generic):
        return _clean(x.item())
    return x


def parse_plan_text(text: str, cfg: Config, source: str = "plan") -> dict[str, Any]:
    """Parse and validate plan TOML (syntax, keys, workspace, gains); the plan dict."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{source}: not valid TOML: {e}") from None
    PlanRunner(cfg, plan_from_dict(data, source))  # raises PlanError/ConfigError
    return data


# --- the simulator with a torque log ----------------------------------------------------------
def sim_emulator(cfg: Config, seed: int = 0, patient: str | None = None):
    """The firmware emulator (wall clock, pty) around the simulator and a virtual patient, with
    ``torque_log``: (monotonic ns, tau1, tau2, enable) of every torque command it received."""
    from rehabdata.drivers import protocol as P
    from rehabdata.drivers.emulator import FirmwareEmulator
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.drivers.physics import RobotSim

    class LoggingEmulator(FirmwareEmulator):
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            self.torque_log: collections.deque = collections.deque(maxlen=100_000)

        def _handle(self, m: Any) -> int:
            r = super()._handle(m)
            if m.TYPE == P.MsgType.TORQUE:
                self.torque_log.append(
                    (time.monotonic_ns(), float(m.tau1), float(m.tau2), bool(m.enable))
                )
            return r

    vp = VirtualPatient(patient, seed=seed) if patient else VirtualPatient(seed=seed)
    sim = RobotSim(cfg, patient=vp, seed=seed)
    return LoggingEmulator(sim, cfg, seed=seed, transport="pty", time_mode="wall")


def _sim_board_main(cfg_dict: dict[str, Any], seed: int, patient: str | None, conn: Any) -> None:
    """Entry point of the simulated board's process: the emulator, driven over ``conn``."""
    from rehabdata import rt
    from rehabdata.config import config_from_dict

    cfg = config_from_dict(cfg_dict)
    if cfg.control.realtime:  # it stands for hardware: host load should not slow its replies
        rt.acquire(priority=40, cpu=None, lock_memory=False, freeze_gc=False)
    emu = sim_emulator(cfg, seed, patient)
    try:
        conn.send(emu.start())
        while True:
            if not conn.poll(0.5):
                continue
            cmd, arg = conn.recv()
            if cmd == "show":
                emu.show_target(None if arg is None else np.asarray(arg, float))
            elif cmd == "stop":
                break
    except (EOFError, OSError, KeyboardInterrupt):
        pass
    finally:
        emu.stop()
        try:
            conn.send(list(emu.torque_log))
        except (OSError, BrokenPipeError):
            pass


class SimBoard:
    """The simulated robot in its own process, as a real board is outside the app: the app's
    page and server never share a CPU lock (GIL) with the physics. Same use as the emulator:
    ``start() -> url``, ``show_target(xy)``, ``stop()``; then ``torque_log``."""

    def __init__(self, cfg: Config, seed: int = 0, patient: str | None = None) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_sim_board_main, args=(cfg.to_dict(), seed, patient,
                                   child), name="rehab-sim-board", daemon=True)  # fmt: skip
        self._child = child
        self.torque_log: list[tuple[int, float, float, bool]] = []

    def start(self, timeout: float = 30.0) -> str:
        self.process.start()
        self._child.close()
        if not self._conn.poll(timeout):
            raise RuntimeError("the simulated board did not start")
        return self._conn.recv()

    def show_target(self, xy: Any) -> None:
        try:
            self._conn.send(("show", None if xy is None else [float(xy[0]), float(xy[1])]))
        except (OSError, BrokenPipeError):
            pass

    def stop(self) -> None:
        try:
            self._conn.send(("stop", None))
            if self._conn.poll(10.0):
                self.torque_log = self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            pass
        self.process.join(5.0)
        if self.process.is_alive():
            self.process.terminate()


def zero_torque_latency_ms(log: Any, since_ns: int) -> float | None:
    """Milliseconds from ``since_ns`` to the zero-torque (or disabled) command in ``log`` after
    which no non-zero enabled command came; None if the log does not end at zero torque.

    (A transient zero before, e.g. while a stale state was being ridden out, does not count.)
    """
    first = None
    for t, t1, t2, en in list(log):
        if t < since_ns:
            continue
        zero = (not en) or (t1 == 0.0 and t2 == 0.0)
        if zero and first is None:
            first = t
        elif not zero:
            first = None
    return None if first is None else (first - since_ns) * 1e-6


# --- one running session --------------------------------------------------------------------
@dataclasses.dataclass
class _Session:
    sid: str
    folder: Path
    plan: dict[str, Any]
    runner: PlanRunner  # an app-side copy: trial paths and durations, never stepped
    shm: Any = None
    emu: Any = None
    control: Any = None
    recorder: Any = None
    queue: Any = None
    rec_stop: Any = None  # the recorder's stop event (the control process is gone)
    started_ns: int = 0
    first_t_ns: int | None = None
    frame: dict[str, Any] | None = None
    frames: int = 0
    reps: int = 0
    successes: int = 0
    block: int = -1
    exercise: str = ""
    level: int = 0
    stop_ns: int | None = None
    page_to_app_ms: float | None = None
    ended: bool = False  # the loop and the recorder are done: the page shows the final status
    shm_closed: bool = False  # _teardown closed the shared memory: nothing may read it now
    gens: dict[int, Any] = dataclasses.field(default_factory=dict)
    paused_s: float = 0.0
    pause_from: float | None = None
    screen_shown: Any = None
    link_hist: Any = dataclasses.field(default_factory=lambda: collections.deque(maxlen=40))


class SessionBackend:
    """Runs sessions for one patient and serves the page's state (see the module docstring)."""

    def __init__(
        self,
        cfg: Config,
        data_dir: str | Path,
        patient: str,
        *,
        plan_file: str | Path | None = None,
        sim: bool = True,
        seed: int = 0,
        lerobot: bool = True,
        virtual_patient: str | None = None,
        realtime: bool | None = None,
    ) -> None:
        if not sim:
            raise UserError("only --sim is available here: a hardware session needs a board URL")
        self.data_dir = Path(data_dir)
        self.patient = patient
        pfiles.patient_dir(data_dir, patient)  # validates the id
        self.base_cfg = cfg
        self.cfg = pfiles.patient_config(cfg, data_dir, patient)
        self.seed, self.lerobot, self.virtual_patient = seed, lerobot, virtual_patient
        self.realtime = realtime
        self.robot = robot_from_config(self.cfg.robot)
        self.ws = user_workspace(self.robot, self.cfg.safety.min_dexterity)
        if plan_file is not None:
            path = Path(plan_file)
            text = read_plan_file(path)  # (missing, a folder, unreadable, not UTF-8: one line)
            self.plan_source = str(path)
        else:
            text = pfiles.read_plan_text(data_dir, patient) or DEFAULT_PLAN
            self.plan_source = "patient plan" if text != DEFAULT_PLAN else "default plan"
        self.plan_text = text
        try:
            self.plan = parse_plan_text(text, self.cfg, self.plan_source)
        except UserError as e:  # (the patient's own plan.toml: which file is wrong, too)
            if self.plan_source != "patient plan":
                raise
            where = pfiles.patient_dir(data_dir, patient) / pfiles.PLAN_NAME
            raise UserError(f"{where}: {e}") from None
        self.lock = threading.RLock()
        self.session: _Session | None = None
        self.starting = False
        #: the session being started (its segment made, the loop not yet running), and a STOP
        #: that came before even that: the loop then starts stopped and never sends torque
        self._launching: _Session | None = None
        self._stop_pending = False
        self._stops = 0  # STOPs pressed so far (a Start that began before one is not run)
        self._params_pending: list[dict[str, Any]] = []  # presets saved while starting
        self.messages: collections.deque = collections.deque(maxlen=500)
        self.trial: dict[str, Any] | None = None
        self.last: dict[str, Any] | None = None  # the last finished session
        self.last_status: dict[str, Any] = {}
        self.sessions: list[dict[str, Any]] = []
        self._ended = threading.Condition(self.lock)
        self._start_error = ""
        self.control_cpu: int | None = None  # reserved by reserve_control_cpu()
        self._reserved: dict[int, set[int]] = {}

    # --- what the page asks for ------------------------------------------------------------
    def scene(self) -> dict[str, Any]:
        c, (a, b) = self.ws.c, self.ws.semi_axes
        th = np.linspace(0, 2 * np.pi, 73)
        boundary = np.stack([c[0] + a * np.cos(th), c[1] + b * np.sin(th)], 1)
        r = self.robot.reach[1]
        x0, x1 = min(c[0] - a, -0.2 * r) - 0.03, max(c[0] + a, 0.2 * r) + 0.03
        y0, y1 = min(c[1] - b, 0.0) - 0.05, c[1] + b + 0.03
        return _clean({
            "bounds": [x0, y0, x1, y1],
            "boundary": boundary.round(4),
            "robot": self.cfg.robot.model,
            "patient": self.patient,
            "exercises": [
                {"name": n, "label": EXERCISE_LABELS.get(n, n), "levels": list(LEVELS[n])}
                for n in TASKS
            ],
            "plan_text": self.plan_text,
        })  # fmt: skip

    def current_trial(self) -> dict[str, Any] | None:
        return self.trial

    def drain_messages(self) -> list[dict[str, Any]]:
        out = []
        while self.messages:
            out.append(self.messages.popleft())
        return out

    def presets(self) -> dict[str, dict[str, dict[str, float]]]:
        out: dict[str, dict[str, dict[str, float]]] = {}
        for ex in TASKS:
            out[ex] = {}
            for lv in LEVELS[ex]:
                p = level_params(self.cfg, ex, int(lv))
                out[ex][str(lv)] = {"stiffness": p.stiffness, "damping": p.damping}
        return out

    # --- commands ----------------------------------------------------------------------------
    def start(
        self, plan: dict[str, Any] | None = None, stops: int | None = None
    ) -> tuple[bool, str]:
        """Start a session with ``plan`` (default: today's plan) in the background; not if a
        STOP came since ``stops`` (:attr:`_stops` when the caller began: a Start prepared
        while STOP was pressed is not run after it)."""
        with self.lock:
            if stops is not None and self._stops != stops:
                return False, "Not started: STOP was pressed."
            if self.session is not None or self.starting:
                return False, "A session is already running."
            self._params_pending.clear()
            self.starting = True
            self._stop_pending = False
            self._start_error = ""
            self.last = None
        plan = dict(plan or self.plan)
        threading.Thread(target=self._start, args=(plan,), name="rehab-app-start",
                         daemon=True).start()  # fmt: skip
        return True, "Starting the session."

    def _start(self, plan: dict[str, Any]) -> None:
        try:
            self._launch(plan)
        except Exception as e:  # noqa: BLE001 - shown to the user
            with self.lock:
                self._start_error = f"{type(e).__name__}: {e}"
                self.starting = False

    def _launch(self, plan: dict[str, Any]) -> None:
        from rehabdata.loop import LoopSpec, start_control_process
        from rehabdata.recorders.manifest import new_session_id
        from rehabdata.recorders.process import recorder_main
        from rehabdata.ring import LoopShm
        from rehabdata.session import release_session_folder, reserve_session_folder

        cfg = self.cfg
        sid = new_session_id()
        runner = PlanRunner(cfg, plan_from_dict(plan, "app plan"), seed=self.seed)
        folder = reserve_session_folder(self.data_dir, self.patient, sid)
        s = _Session(sid, folder, plan, runner)
        ctx = mp.get_context("spawn")
        try:
            s.queue = ctx.Queue()
            s.rec_stop = ctx.Event()  # set when the control process is gone (see _monitor)
            s.shm = LoopShm.create(int(cfg.control.ring_frames))
        except BaseException:  # (/dev/shm full, say: the empty folder would stay behind)
            release_session_folder(folder)
            raise
        with self.lock:
            self._launching = s
            if self._stop_pending:
                s.shm.estop()
                s.stop_ns = time.monotonic_ns()
        try:
            info = {**plan, "source": "rehab app", "plan_source": self.plan_source}
            s.recorder = ctx.Process(
                target=recorder_main,
                args=(s.shm.name, str(folder), sid, self.patient, cfg.to_dict(), info,
                      {"lerobot": self.lerobot, "reserved": True}, s.rec_stop, s.queue),
                name="rehab-recorder", daemon=True,
            )  # fmt: skip
            s.recorder.start()
            t_end = time.monotonic() + 60
            while not (folder / "manifest.json").exists():
                if not s.recorder.is_alive() or time.monotonic() > t_end:
                    raise RuntimeError("the recorder did not start")
                time.sleep(0.01)
            s.emu = SimBoard(cfg, self.seed, self.virtual_patient)
            url = s.emu.start()
            spec = LoopSpec(
                cfg=cfg, url=url, shm_name=s.shm.name,
                controller=("rehabdata.app.controller:app_controller",
                            {"plan": plan, "seed": self.seed}),
                realtime=cfg.control.realtime if self.realtime is None else self.realtime,
                rt_kwargs={"cpu": -1},
            )  # fmt: skip
            s.control = start_control_process(spec, s.shm)
            s.control.keep_off([s.recorder.pid, s.emu.process.pid])
        except BaseException:
            with self.lock:
                self._launching = None
            s.rec_stop.set()  # (the recorder closes what it has, as at a session's end)
            self._teardown(s)
            if (folder / "manifest.json").exists():  # never left "recording"
                from rehabdata.session import close_abandoned

                try:
                    close_abandoned(
                        folder,
                        s.recorder.exitcode if s.recorder is not None else None,
                        s.control.exitcode if s.control is not None else None,
                    )
                except Exception:  # noqa: BLE001 - the start's own error is the one to tell
                    pass
            else:  # no session began in it: the reserved folder goes
                release_session_folder(folder)
            raise
        s.started_ns = time.monotonic_ns()
        with self.lock:
            self.session, self.starting, self.trial = s, False, None
            self._launching = None
            pending, self._params_pending = self._params_pending, []
            for m in pending:  # (saved while it started, after its config was read)
                s.shm.send_command(m)
        self.messages.append({"type": "trial", "path": [], "targets": [], "channel_width": 0})
        threading.Thread(target=self._monitor, args=(s,), name="rehab-app-monitor",
                         daemon=True).start()  # fmt: skip

    def stop(self, sent_at_ms: float | None = None) -> tuple[bool, str]:
        """Emergency stop: the e-stop flag (zero torque at the loop's next tick).
        ``sent_at_ms``: the page's clock (epoch ms) when STOP was pressed, to measure the delay."""
        with self.lock:
            self._stops += 1
            s = self.session
            if s is None and self.starting:  # STOP while starting: it starts stopped
                self._stop_pending = True
                if self._launching is not None:
                    self._launching.shm.estop()
                    self._launching.stop_ns = time.monotonic_ns()
                return True, "Stopped. The session will not start."
        if s is None:
            return False, "No session is running."
        with self.lock:  # never on a closed segment (_teardown); once closed the loop is gone
            if not s.shm_closed:
                s.shm.estop()
        if s.stop_ns is None:
            s.stop_ns = time.monotonic_ns()
            if sent_at_ms is not None:
                s.page_to_app_ms = time.time() * 1e3 - sent_at_ms
        return True, "Stopped. The robot is not pushing."

    def pause(self) -> tuple[bool, str]:
        s = self.session
        if s is None:
            if self.starting:
                return False, "The session is starting: press Pause once it runs, or STOP."
            return False, "No session is running."
        with self.lock:
            if not s.shm_closed:
                s.shm.set_pause(True)
        if s.pause_from is None:
            s.pause_from = time.monotonic()
        return True, "Paused."

    def resume(self) -> tuple[bool, str]:
        s = self.session
        if s is None:
            return False, "No session is running."
        with self.lock:
            if not s.shm_closed:
                s.shm.set_pause(False)
        if s.pause_from is not None:
            s.paused_s += time.monotonic() - s.pause_from
            s.pause_from = None
        return True, "Continuing."

    def select(self, exercise: str, level: int, seconds: float) -> tuple[bool, str]:
        """Run one exercise now (when no session is running)."""
        if exercise not in TASKS:
            return False, f"Unknown exercise {exercise!r}."
        if level not in LEVELS[exercise]:
            return False, f"{EXERCISE_LABELS[exercise]} allows levels {list(LEVELS[exercise])}."
        if not 5 <= seconds <= 1800:
            return False, "Duration must be between 5 and 1800 seconds."
        if self.session is not None or self.starting:
            return False, "A session is running: press STOP first."
        stops = self._stops  # (the plan's check takes a while: a STOP meanwhile wins)
        plan = {
            "name": f"{exercise} level {level}",
            "block": [{"exercise": exercise, "level": level, "seconds": float(seconds)}],
        }
        try:
            PlanRunner(self.cfg, plan_from_dict(plan, "selection"))
        except UserError as e:
            return False, str(e)
        ok, msg = self.start(plan, stops)
        return ok, (f"Starting {EXERCISE_LABELS[exercise]}, level {level}, for {seconds:g} s."
                    if ok else msg)  # fmt: skip

    def set_preset(
        self, exercise: str, level: int, stiffness: float, damping: float, who: str
    ) -> tuple[bool, str]:
        """Validate, save (patient config, with who and when) and apply a preset."""
        if exercise not in TASKS:
            return False, f"Unknown exercise {exercise!r}."
        if level not in LEVELS[exercise]:
            return False, f"{EXERCISE_LABELS[exercise]} has no level {level}."
        why = check_preset(self.cfg, level, stiffness, damping)
        if why:
            return False, f"Refused: {why}. Nothing was changed."
        stiffness, damping = stiffness + 0.0, damping + 0.0  # (-0 is 0: shown "0 N/m")
        who = (who or "specialist").strip() or "specialist"
        try:
            with pfiles.FILES_LOCK:  # (presets from two pages: one after the other)
                # (and today's plan must still run with it: a lower damping lowers the bound
                # its assist-as-needed blocks may reach, and Start would be refused)
                rec = pfiles.save_preset(self.data_dir, self.patient, exercise, level,
                                         stiffness, damping, who, self.base_cfg,
                                         check=self._plan_runs)  # fmt: skip
                self.cfg = pfiles.patient_config(self.base_cfg, self.data_dir, self.patient)
        except UserError as e:  # (save_preset checks everything before it writes)
            return False, f"Refused: {e}. Nothing was changed."
        params = {"exercise": exercise, "level": level, "stiffness": stiffness,
                  "damping": damping}  # fmt: skip
        msg = {"cmd": "params", "params": params, "who": who, "at": rec["at"]}
        where = f"saved to {self.patient}'s settings"
        with self.lock:
            s = self.session
            if s is None and self.starting:  # (sent once it runs: its config is read already)
                self._params_pending.append(msg)
        if s is not None and not s.ended:
            with self.lock:
                sent = not s.shm_closed and s.shm.send_command(msg)
            if not sent:
                return False, f"{where.capitalize()}, but the robot did not take it (busy)."
            now = s.exercise == exercise and s.level == level
            where += "; applied now" if now else "; applies when that exercise runs"
        return True, (f"{EXERCISE_LABELS[exercise]}, level {level}: stiffness {stiffness:g} N/m, "
                      f"damping {damping:g} N·s/m {where} (by {who}).")  # fmt: skip

    def _plan_runs(self, cfg: Config) -> None:
        """Refuse (PlanError) a config with which today's plan would not run."""
        try:
            PlanRunner(cfg, plan_from_dict(self.plan, "today's plan"))
        except UserError as e:
            raise UserError(f"{e} (with this preset, today's plan could not start)") from None

    def set_plan(self, text: str) -> tuple[bool, str]:
        size = len(text.encode("utf-8", "surrogatepass"))
        if size > MAX_TEXT_FILE_BYTES:  # (the app would not read it back at its next start)
            return False, f"Not saved: the plan is {size} bytes, at most {MAX_TEXT_FILE_BYTES}."
        try:
            plan = parse_plan_text(text, self.cfg, "plan")
        except UserError as e:
            return False, f"Not saved: {e}"
        pfiles.save_plan_text(self.data_dir, self.patient, text)
        self.plan_text, self.plan, self.plan_source = text, plan, "patient plan"
        n = len(plan["block"])
        return True, f"Plan saved ({n} block{'s' if n != 1 else ''}); it runs at the next Start."

    # --- the live feed -----------------------------------------------------------------------
    def _monitor(self, s: _Session) -> None:
        from rehabdata.session import LOOP_GONE_S

        recorder_done = False
        gone_at = None
        while True:
            try:
                while True:
                    self._on_message(s, s.queue.get(timeout=0.005))
            except queue_mod.Empty:
                pass
            except (EOFError, OSError):
                time.sleep(0.005)
            self._screen(s)
            c_alive, r_alive = s.control.alive, s.recorder.is_alive()
            if not r_alive and c_alive and not recorder_done:
                recorder_done = True
                s.shm.estop()  # no recording: stop the robot
            if not c_alive and r_alive:  # the loop ended, or died: once what it sent is
                gone_at = gone_at or time.monotonic()  # drained, the recorder closes
                if time.monotonic() - gone_at > LOOP_GONE_S:
                    s.rec_stop.set()
            if not c_alive and not r_alive:
                break
        self._finish(s)

    def _screen(self, s: _Session) -> None:
        # the simulator's stand-in for the patient's eyes (the loop says what the screen shows)
        st = s.shm.status
        xy = np.array(st["screen"]) if st["screen_on"] else None
        last = s.screen_shown
        if (xy is None) != (last is None) or (
            xy is not None and float(np.linalg.norm(xy - last)) >= 0.02
        ):
            s.screen_shown = xy
            s.emu.show_target(xy)

    def _on_message(self, s: _Session, msg: dict[str, Any]) -> None:
        kind = msg.get("kind")
        if kind == "frame":
            if s.first_t_ns is None:
                s.first_t_ns = msg["t_ns"]
            s.frame, s.frames = msg, msg["frames"]
        elif kind == "events":
            for ev in msg["events"]:
                self._on_event(s, ev)

    def _on_event(self, s: _Session, ev: dict[str, Any]) -> None:
        k, d = ev.get("kind"), ev.get("data") or {}
        if k == "BLOCK_START":
            s.block, s.exercise, s.level = (
                int(d.get("block", 0)),
                d.get("exercise", ""),
                int(d.get("level", 0)),
            )
        elif k == "TRIAL_START":
            self.trial = self._trial_message(s, {**d, "trial_index": ev.get("trial_index", -1)})
            self.messages.append({"type": "trial", **self.trial})
        elif k == "TRIAL_END":
            s.reps += 1
        elif k == "SUCCESS":
            s.successes += 1
            self.messages.append(
                {"type": "event", "kind": "SUCCESS", "message": random.choice(PRAISE)}
            )
            return
        self.messages.append({"type": "event", "kind": k, "message": ev.get("message", "")})

    def _trial_message(self, s: _Session, d: dict[str, Any]) -> dict[str, Any]:
        b = int(d.get("block", s.block))
        r = s.runner
        gen = s.gens.get(b)
        if gen is None and 0 <= b < len(r.plan.blocks):
            blk = r.plan.blocks[b]
            gen = generate(blk.exercise, r.params[b], r.ws, r.dt_ref, r._rng(b))
            s.gens[b] = gen
        goal = d.get("goal")
        path = None
        tol = 0.015
        if gen is not None:
            tr = next(gen)  # the k-th trial of block b is the k-th trial the runner drew
            tol = float(tr.tolerance)
            same = goal is None or (tr.goal is not None and np.allclose(tr.goal, goal, atol=1e-6))
            if same:
                p = tr.path
                step = max(1, len(p) // 200)
                path = p[::step].round(4)
        if path is None:
            hand = s.frame["hand"] if s.frame else goal
            path = [hand, goal] if goal is not None else []
        level = int(d.get("level", s.level))
        return _clean({
            "trial_index": ev_int(d, "trial_index", -1),
            "exercise": d.get("exercise", s.exercise),
            "path": path,
            "channel_width": float(d.get("channel_width") or 0.0) if level == 2 else 0.0,
            "targets": [goal] if goal is not None else [],
            "target_radius": tol,
            "task": d.get("task") or TASKS.get(d.get("exercise", ""), ""),
        })  # fmt: skip

    def _finish(self, s: _Session) -> None:
        from rehabdata.session import close_abandoned

        s.control.join(5.0)
        s.recorder.join(10.0)
        with self.lock:
            # the page's state (snapshot) reads the final status from here on, never the shared
            # memory _teardown is about to close
            self.last_status = s.shm.status_dict()
            s.ended = True
        status = self.last_status
        self._teardown(s)  # the board's torque log comes back when it stops
        latency = None
        if s.stop_ns is not None and s.emu is not None:
            latency = zero_torque_latency_ms(s.emu.torque_log, s.stop_ns)
        try:  # (a recorder that died left it open: closed as interrupted)
            manifest = close_abandoned(s.folder, s.recorder.exitcode, s.control.exitcode)
        except Exception:  # noqa: BLE001
            manifest = {"status": "unknown"}
        with self._ended:
            self.last = {
                "session_id": s.sid,
                "folder": str(s.folder),
                "status": manifest.get("status"),
                "reps": s.reps,
                "reps_total": self._reps_total(s.runner),
                "successes": s.successes,
                "stopped": s.stop_ns is not None,
                "stop_to_zero_torque_ms": latency,
                "control_result": s.control.result or {},
                "loop_status": status,
                "torque_log": list(s.emu.torque_log) if s.emu is not None else [],
                "stop_ns": s.stop_ns,
                "page_to_app_ms": s.page_to_app_ms,
            }
            self.last_status = status
            self.sessions.append(self.last)
            self.session = None
            self._ended.notify_all()
        self.messages.append({"type": "event", "kind": "SESSION_CLOSED",
                              "message": f"Session {s.sid} saved."})  # fmt: skip

    def _teardown(self, s: _Session) -> None:
        if s.control is not None and s.control.alive:
            s.control.stop(5.0)
        if s.recorder is not None and s.recorder.is_alive():
            s.recorder.join(10.0)
            if s.recorder.is_alive():
                s.recorder.terminate()
        if s.emu is not None:
            try:
                s.emu.stop()
            except Exception:  # noqa: BLE001
                pass
        if s.shm is not None:
            with self.lock:  # snapshot, stop, pause read it under the lock
                s.shm_closed = True
                s.shm.close()
                s.shm.unlink()

    def wait_ended(self, timeout: float = 30.0) -> dict[str, Any] | None:
        """Block until no session runs (for tests and the CLI); the last session's summary."""
        deadline = time.monotonic() + timeout
        with self._ended:
            while (self.session is not None or self.starting) and time.monotonic() < deadline:
                self._ended.wait(0.1)
        return self.last

    @property
    def wants_realtime(self) -> bool:
        """Real-time requests on (``realtime`` given, else the patient's ``control.realtime``)."""
        return bool(self.cfg.control.realtime if self.realtime is None else self.realtime)

    def reserve_control_cpu(self) -> int | None:
        """Keep this process off the control loop's CPU until :meth:`close`, and so what it
        starts from now on: the recorder, the simulated board, a browser opened by
        ``rehab app --open`` (a child inherits the mask). ``rehab app`` calls it at start.
        Returns the CPU (None on one CPU, or without real-time)."""
        on = self.wants_realtime
        if on and self.control_cpu is None:
            self.control_cpu = rt.control_cpu(-1)
            if self.control_cpu is not None:
                self._reserved = rt.reserve(self.control_cpu)
        return self.control_cpu

    def close(self) -> None:
        """Stop any session (zero torque) and wait for its files to close; give the loop's CPU
        back to this process."""
        if self.session is not None or self.starting:
            self.stop()
        self.wait_ended(30.0)
        if self.control_cpu is not None:
            rt.unreserve(self.control_cpu, self._reserved)
            self.control_cpu = None

    # --- the state message ---------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any] | None:
        s = self.session
        if s is None:
            return self._idle_state()
        f = s.frame
        with self.lock:  # _finish marks the session ended before _teardown closes the segment
            if s.ended or s.shm_closed:
                st, paused = self.last_status, False
            else:
                st, paused = s.shm.status_dict(), bool(s.shm.paused)
        out: dict[str, Any] = {
            "running": True,
            "paused": paused,
            "session_id": s.sid,
            "status": self._status(s, st, paused),
            "exercise": s.exercise,
            "exercise_label": self._label(s.exercise, s.level),
            "task": TASKS.get(s.exercise, ""),
            "level": s.level,
            "reps": s.reps,
            "reps_total": self._reps_total(s.runner),
        }
        if f is not None:
            paused = s.paused_s + (time.monotonic() - s.pause_from if s.pause_from else 0.0)
            elapsed = max(0.0, (f["t_ns"] - (s.first_t_ns or f["t_ns"])) * 1e-9 - paused)
            total = s.runner.expected_duration
            q = np.asarray(f["q"])
            out.update({
                "hand": f["hand"],
                "target": f["screen"],
                "target_pos": f["target_pos"],
                "target_radius": (self.trial or {}).get("target_radius", 0.015),
                "links": self.robot.link_points(q).round(4),
                "stiffness": f["stiffness"],
                "damping": f["damping"],
                "trial_index": f["trial_index"],
                "phase": f["phase"],
                "time_left_s": max(0.0, total - elapsed),
                "progress": min(1.0, elapsed / total) if total > 0 else 0.0,
                "frames": s.frames,
            })  # fmt: skip
        return _clean(out)

    def _plan_reps(self) -> int | None:
        reps = [b.get("repetitions") for b in self.plan.get("block", [])]
        return None if any(r is None for r in reps) else int(sum(reps))

    def _reps_total(self, runner: PlanRunner) -> int | None:
        reps = [b.repetitions for b in runner.plan.blocks]
        return None if any(r is None for r in reps) else int(sum(reps))

    def _label(self, exercise: str, level: int) -> str:
        if not exercise:
            return "Getting ready"
        return f"{EXERCISE_LABELS.get(exercise, exercise)} ({LEVEL_LABELS.get(level, '')})"

    def _idle_state(self) -> dict[str, Any]:
        last = self.last
        if self.starting:
            status = {
                "level": "warn",
                "text": "Starting the session…",
                "action": "Rest your hand on the handle. The robot will not move yet.",
            }
        elif self._start_error:
            status = {
                "level": "bad",
                "text": "The session could not start.",
                "action": f"Check the robot is plugged in and switched on, then press "
                f"Start again. ({self._start_error})",
            }
        elif last is not None:
            if last.get("stopped"):
                status = {
                    "level": "ok",
                    "text": "Stopped. The robot is not pushing.",
                    "action": "Your session so far is saved. Press Start to begin again.",
                }
            elif last.get("status") == "complete":
                status = {
                    "level": "ok",
                    "text": "Session finished and saved. Well done!",
                    "action": "You can let go of the handle.",
                }
            else:
                status = {"level": "bad", "text": "The session ended because of a problem.",
                          "action": "Let go of the handle. If it happens again, call your "
                                    "therapist."}  # fmt: skip
        else:
            status = {
                "level": "ok",
                "text": "Ready.",
                "action": "Sit comfortably, hold the handle, and press Start.",
            }
        if last is None:
            reps, total, progress = 0, self._plan_reps(), 0.0
        else:  # how far the last session got, of its own plan's total
            reps, total = last["reps"], last.get("reps_total")
            if last.get("status") == "complete":
                progress = 1.0
            else:
                progress = min(1.0, reps / total) if total else 0.0
        out = {"running": False, "paused": False, "status": status,
               "exercise_label": "–", "reps": reps, "reps_total": total,
               "time_left_s": None, "progress": progress}  # fmt: skip
        return out

    def _status(self, s: _Session, st: dict[str, Any], paused: bool) -> dict[str, str]:
        """The status block in plain words, with what to do."""
        phase = st.get("phase", "created")
        link = st.get("crc_errors", 0) + st.get("drops", 0) + st.get("sequence_gaps", 0)
        if phase in ("running", "paused"):
            s.link_hist.append((time.monotonic(), link, st.get("reconnects", 0)))
        t0, l0, r0 = s.link_hist[0] if s.link_hist else (0.0, link, st.get("reconnects", 0))
        faults = int(st.get("fault_flags", 0))
        if phase == "failed" or st.get("error"):
            return {"level": "bad", "text": "The robot stopped because of a problem.",
                    "action": "Let go of the handle. Switch the robot off and on, then press "
                              "Start. If it happens again, call your therapist."}  # fmt: skip
        if faults:
            names = ", ".join(f.name.replace("_", " ").lower() for f in Fault if f and faults & f)
            if faults & (Fault.DISCONNECTED | Fault.STALE_STATE | Fault.WATCHDOG):
                action = "Check that the robot's USB cable is plugged in firmly. It will "
                action += "start again by itself when the connection is back."
            else:
                action = "Let go of the handle for a moment. If it keeps happening, switch the "
                action += "robot off and on and call your therapist."
            return {"level": "bad", "text": f"The robot is not pushing: {names}.",
                    "action": action}  # fmt: skip
        if s.stop_ns is not None:
            return {"level": "warn", "text": "Stopping. The robot is not pushing.",
                    "action": "Saving your session…"}  # fmt: skip
        if phase in ("created", "starting", "handshake") or not st.get("connected"):
            return {"level": "warn", "text": "Connecting to the robot…",
                    "action": "Wait a moment. If this lasts more than 10 seconds, check the USB "
                              "cable and that the robot is switched on."}  # fmt: skip
        if phase == "zeroing" or not st.get("zeroed"):
            return {"level": "warn", "text": "Finding the robot's zero position…",
                    "action": "Keep your hand still on the handle."}  # fmt: skip
        if phase == "paused" or paused:
            return {"level": "warn", "text": "Paused. The robot is not pushing.",
                    "action": "Press Continue when you are ready."}  # fmt: skip
        if link - l0 > 5 or st.get("reconnects", 0) > r0:
            return {
                "level": "warn",
                "text": "Robot connected, but the connection is unreliable.",
                "action": "Check the USB cable; keep it away from the power supply.",
            }
        if phase == "ramp":
            return {"level": "ok", "text": "Robot connected and zeroed. Starting gently…",
                    "action": ""}  # fmt: skip
        if phase in ("stopping", "stopped"):
            return {"level": "ok", "text": "Finishing and saving your session…", "action": ""}
        return {"level": "ok", "text": "Robot connected and zeroed. All good.", "action": ""}


def ev_int(d: dict[str, Any], key: str, default: int) -> int:
    try:
        return int(d.get(key, default))
    except (TypeError, ValueError):
        return default


__all__ = ["SessionBackend", "parse_plan_text", "zero_torque_latency_ms"]
