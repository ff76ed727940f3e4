"""Wire protocol, driver hot path and lock-step emulator throughput.

Figures, each with its baseline run here in the same process:

1. frame encode+decode (state report): protocol vs ``struct`` pack/unpack alone (the floor);
2. driver hot path over a pty, ``latest()`` with one state waiting + ``send_torque()``, vs the
   raw ``os.write``/``os.read`` of the same bytes;
3. lock-step virtual time with the emulator in process (direct transport, real driver): simulated
   seconds per wall second, vs the physics alone (``RobotSim.advance`` + ``sensors``).
"""

from __future__ import annotations

import os
import time
import tty

import numpy as np


def _per_call_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def bench_codec(n: int = 20000) -> dict:
    from rehabdata.drivers import protocol as P

    s = P.State(seq=5, board_time_us=123456, encoder_counts=(1234, -5678))
    frame = P.encode(s)
    dec = P.FrameDecoder()
    payload = P.payload_of(s)
    proto = _per_call_us(lambda: dec.feed(P.encode(s)), n)
    base = _per_call_us(lambda: P.STATE_HEAD.unpack_from(payload + b"", 0), n)
    enc = P.TorqueEncoder()
    torque = _per_call_us(lambda: enc.encode(1, True, 0.1, 0.2), n)
    return {
        "state_encode_decode_us": proto,
        "struct_unpack_only_us": base,
        "codec_ratio": proto / base,
        "torque_encode_us": torque,
        "state_frame_bytes": len(frame),
    }


def bench_hot_path(n: int = 5000) -> dict:
    from rehabdata.config import Config
    from rehabdata.drivers import protocol as P
    from rehabdata.drivers.board import BoardDriver
    from rehabdata.drivers.emulator import FirmwareEmulator
    from rehabdata.drivers.physics import RobotSim

    cfg = Config()
    emu = FirmwareEmulator(RobotSim(cfg), cfg, transport="pty")
    b = BoardDriver(emu.start(), cfg)
    b.open()
    emu.pause()
    master = emu.transport.master
    frames = [P.encode(P.State(seq=i + 10)) for i in range(n)]
    tl = np.empty(n)
    for i, fr in enumerate(frames):
        os.write(master, fr)
        t0 = time.perf_counter()
        b.latest()
        b.send_torque((0.1, 0.1))
        tl[i] = time.perf_counter() - t0
        if i % 100 == 0:
            while emu.transport.read():
                pass
    b.close()
    emu.stop()
    # baseline: the same bytes through a raw pty, no framing, no driver
    m, s = os.openpty()
    tty.setraw(m)
    os.set_blocking(m, False)
    os.set_blocking(s, False)
    tf = frames[0]
    tq = P.encode(P.TorqueCommand(1, 1, 0.1, 0.1))
    tb = np.empty(n)
    for i in range(n):
        os.write(m, tf)
        t0 = time.perf_counter()
        try:
            os.read(s, 4096)
        except BlockingIOError:
            pass
        os.write(s, tq)
        tb[i] = time.perf_counter() - t0
        if i % 100 == 0:
            try:
                while os.read(m, 65536):
                    pass
            except BlockingIOError:
                pass
    os.close(m)
    os.close(s)
    med, base = float(np.median(tl)) * 1e6, float(np.median(tb)) * 1e6
    return {
        "latest_plus_send_us_median": med,
        "latest_plus_send_us_p99": float(np.percentile(tl, 99)) * 1e6,
        "raw_pty_read_write_us_median": base,
        "hot_path_ratio": med / base,
    }


def bench_lockstep(seconds: float = 10.0) -> dict:
    from rehabdata.config import Config
    from rehabdata.drivers.board import BoardDriver
    from rehabdata.drivers.emulator import emulator_for
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.drivers.physics import RobotSim

    cfg = Config()
    n = round(seconds * cfg.control.rate_hz)
    emu = emulator_for(cfg, transport="direct")
    b = BoardDriver(emu.start(), cfg, clock=emu)
    b.open()
    b.zero()
    emu.show_target((0.05, 0.4))
    t0 = time.perf_counter()
    for _ in range(n):
        b.step((0.05, 0.05))
    emu_x = seconds / (time.perf_counter() - t0)
    emu.stop()
    sim = RobotSim(cfg, patient=VirtualPatient(seed=0))
    sim.patient.show_target((0.05, 0.4))
    period = 1.0 / cfg.control.rate_hz
    t0 = time.perf_counter()
    for _ in range(n):
        sim.command((0.05, 0.05), True)
        sim.advance(period)
        sim.sensors()
    phys_x = seconds / (time.perf_counter() - t0)
    return {
        "lockstep_sim_s_per_wall_s": emu_x,
        "physics_only_sim_s_per_wall_s": phys_x,
        "lockstep_vs_physics_ratio": emu_x / phys_x,
    }


def main(argv: list[str]) -> dict:
    out: dict = {}
    out.update(bench_codec())
    out.update(bench_hot_path())
    out.update(bench_lockstep())
    for k, v in out.items():
        print(f"{k:36s} {v:10.3f}" if isinstance(v, float) else f"{k:36s} {v}")
    print("(timings are noisy on a shared 2-core machine)")
    return out


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
