"""Shared-memory ring: round trips, wrap-around, overflow, another process, no allocation."""

from __future__ import annotations

import struct
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from rehabdata.ring import LoopPhase, LoopShm
from rehabdata.schema import FRAME_DTYPE


def _fill(ring, i: int) -> None:
    ring.view("tick")[0] = i
    ja = ring.view("joint_angle")
    ja[0], ja[1] = 0.5 * i, -float(i)


def test_round_trip_and_wrap_around():
    with LoopShm.create(64) as shm:
        r = LoopShm.attach(shm.name)
        got = []
        for i in range(1000):
            _fill(shm.frames, i)
            assert shm.frames.push()
            if i % 37 == 0:
                got.append(r.frames.read())
        got.append(r.frames.read())
        frames = np.concatenate(got)
        assert frames.dtype == FRAME_DTYPE
        np.testing.assert_array_equal(frames["tick"], np.arange(1000))
        np.testing.assert_array_equal(frames["joint_angle"][:, 0], 0.5 * np.arange(1000))
        assert shm.frames.overflows == 0
        r.close()


def test_full_ring_drops_and_counts_never_blocks():
    with LoopShm.create(64) as shm:
        for i in range(100):
            _fill(shm.frames, i)
            shm.frames.push()
        assert shm.frames.overflows == 36
        assert shm.status_dict()["ring_overflows"] == 36
        frames = shm.frames.read()
        np.testing.assert_array_equal(frames["tick"], np.arange(64))  # the newest were dropped
        _fill(shm.frames, 100)
        assert shm.frames.push()
        assert shm.frames.read()["tick"].tolist() == [100]  # the gap shows in tick


def test_events_commands_flags_status():
    with LoopShm.create(64, n_events=4, event_bytes=64) as shm:
        other = LoopShm.attach(shm.name)
        assert shm.events.push_json({"kind": "NOTE", "tick": 3})
        assert not shm.events.push(b"x" * 65)  # too long: refused and counted
        assert other.events.pop_json() == [{"kind": "NOTE", "tick": 3}]
        for _ in range(5):
            shm.events.push(b"{}")
        assert shm.events.overflows == 2
        assert other.control_word() == 0
        other.set_pause(True)
        assert shm.control_word() != 0 and shm.paused
        other.set_pause(False)
        other.estop()
        assert shm.estop_requested and not shm.stop_requested
        other.send_command({"cmd": "params", "params": {"stiffness": 200}})
        assert shm.commands.pending()
        assert shm.commands.pop_json()[0]["params"]["stiffness"] == 200
        shm.status["phase"] = int(LoopPhase.RUNNING)
        shm.status["tick"] = 42
        shm.set_error("boom")
        d = other.status_dict()
        assert d["phase"] == "running" and d["tick"] == 42 and d["error"] == "boom"
        other.close()


PRODUCER = """
import sys
from rehabdata.ring import LoopShm
shm = LoopShm.attach(sys.argv[1])
ring = shm.frames
tick, ja = ring.view("tick"), ring.view("joint_angle")
for i in range(int(sys.argv[2])):
    tick[0] = i
    ja[0], ja[1] = 0.5 * i, -float(i)
    while not ring.push():
        pass
shm.close()
"""


def test_another_process_produces_while_we_consume():
    with LoopShm.create(128) as shm:
        p = subprocess.Popen([sys.executable, "-c", PRODUCER, shm.name, "20000"])
        got = []
        while p.poll() is None or shm.frames.available():
            got.append(shm.frames.read())
        assert p.wait() == 0
        frames = np.concatenate(got)
        np.testing.assert_array_equal(frames["tick"], np.arange(20_000))
        np.testing.assert_array_equal(frames["joint_angle"][:, 1], -np.arange(20_000.0))


def test_push_does_not_allocate():
    with LoopShm.create(4096) as shm:
        ring = shm.frames
        tick = ring.view("tick")
        for i in range(100):
            tick[0] = i
            ring.push()
        tracemalloc.start()
        before = tracemalloc.take_snapshot()
        for i in range(3000):
            tick[0] = i
            ring.push()
        after = tracemalloc.take_snapshot()
        tracemalloc.stop()
        grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
        assert grown < 4096  # a few snapshot-internal blocks at most, not 3000 records


def test_frame_struct_packs_what_numpy_stores():
    """frame_struct's flat packing of a record equals NumPy's field assignment, element by
    element, for random values of every field (and the loop's float32 overflow rule)."""
    from rehabdata.loop import _push_cast
    from rehabdata.ring import frame_struct

    packer, index = frame_struct(FRAME_DTYPE)
    assert packer.size == FRAME_DTYPE.itemsize
    rng = np.random.default_rng(3)
    rec = np.zeros(1, FRAME_DTYPE)
    flat = [0] * len(packer.unpack(bytes(packer.size)))
    for name in FRAME_DTYPE.names:
        ft = FRAME_DTYPE.fields[name][0]
        base, shape = ft.subdtype if ft.subdtype else (ft, ())
        n = int(np.prod(shape)) if shape else 1
        if base.kind == "f":
            vals = rng.normal(0, 100, n).tolist()
        else:
            info = np.iinfo(base)
            vals = rng.integers(max(info.min, -1000), min(info.max, 1000), n).tolist()
        rec[name] = np.array(vals).reshape(shape) if shape else vals[0]
        flat[index[name] : index[name] + n] = vals
    assert packer.pack(*flat) == rec.tobytes()
    # through a ring slot
    shm = LoopShm.create(8)
    try:
        assert shm.frames.push_values(flat, packer)
        got = shm.frames.read()
        assert got.tobytes() == rec.tobytes()
        # what struct refuses and NumPy casts (a plug-in's float in an int field, None in a
        # float, a finite float beyond float32) goes through the loop's per-field fallback
        odd = list(flat)
        odd[index["kf_innovation"]] = 1e300
        odd[index["assist_level"]] = 2.0
        odd[index["stiffness"]] = None
        for bad in (
            {"kf_innovation": 1e300},
            {"assist_level": 2.0},
            {"stiffness": None},
        ):
            one = list(flat)
            for k, v in bad.items():
                one[index[k]] = v
            with pytest.raises((OverflowError, struct.error, TypeError)):
                shm.frames.push_values(one, packer)
        assert shm.frames.available() == 0  # nothing half-written was published
        assert _push_cast(shm.frames, index, odd)
        got = shm.frames.read()
        assert got["kf_innovation"][0, 0] == np.inf
        assert got["assist_level"][0] == 2 and np.isnan(got["stiffness"][0])
        rec2 = rec.copy()
        with np.errstate(over="ignore"):
            rec2["kf_innovation"][0, 0] = 1e300
        rec2["assist_level"], rec2["stiffness"] = 2, np.nan
        assert got.tobytes() == rec2.tobytes()
    finally:
        shm.close()
        shm.unlink()


def test_status_writer_writes_what_the_fields_read_back():
    """The loop's one-call status write lands in the named fields, as another process reads
    them, and leaves the fields around them alone; fields that are not adjacent, or not
    scalars, are refused."""
    with LoopShm.create(8) as shm:
        other = LoopShm.attach(shm.name)
        shm.status["rate_hz"] = 250.0
        shm.status["overruns"] = 7
        write = shm.status_writer("tick", "t_ns", "fault_flags", "safety_flags")
        write(123_456, 9_876_543_210_123, 0x201, 0x800)
        st = other.status
        assert int(st["tick"]) == 123_456 and int(st["t_ns"]) == 9_876_543_210_123
        assert int(st["fault_flags"]) == 0x201 and int(st["safety_flags"]) == 0x800
        assert float(st["rate_hz"]) == 250.0 and int(st["overruns"]) == 7
        with pytest.raises(ValueError, match="fault_flags"):
            shm.status_writer("tick", "fault_flags")  # t_ns lies between them
        with pytest.raises(TypeError, match="screen"):
            shm.status_writer("screen_on", "screen")
        other.close()
