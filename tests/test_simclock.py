"""The emulated clock of a lockstep fleet (`vehicle/simclock.py`) and the world's waiting for cars."""

import subprocess
import sys
import textwrap
from types import SimpleNamespace

import pytest

from marlcc.vehicle.hil_sim import fleet as fleet_mod
from marlcc.vehicle.hil_sim.fleet import Fleet, FleetOptions
from marlcc.vehicle.ratekeeper import RateKeeper
from marlcc.vehicle.simclock import ClockReader, ClockStalled, ClockWriter


def test_a_reader_sees_what_the_writer_wrote(tmp_path):
    w = ClockWriter(tmp_path / "clock", epoch_wall_s=1000.0)
    r = ClockReader(tmp_path / "clock")
    assert r.read() == (0.0, 1000.0)
    w.set(1.25)
    assert r.monotonic() == pytest.approx(1.25) and r.wall() == pytest.approx(1001.25)
    assert w.now() == 1.25 and w.wall() == 1001.25
    with pytest.raises(ValueError, match="forwards"):
        w.set(1.0)


def test_a_missing_or_foreign_file_is_refused_with_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="HIL world running"):
        ClockReader(tmp_path / "nothing")
    (tmp_path / "short").write_bytes(b"MCLK")
    with pytest.raises(ValueError, match="bytes"):
        ClockReader(tmp_path / "short")
    (tmp_path / "other").write_bytes(b"x" * 64)
    with pytest.raises(ValueError, match="not an emulated clock"):
        ClockReader(tmp_path / "other")


class FakeHost:
    """The host's sleep and monotonic clock; each sleep lets the world advance the emulated clock by `step`."""

    def __init__(self, writer: ClockWriter, step: float) -> None:
        self.writer, self.step, self.t, self.sleeps = writer, step, 0.0, []

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s
        if self.step:
            self.writer.set(self.writer.now() + self.step)

    def clock(self) -> float:
        return self.t


def test_sleep_lasts_until_the_emulated_clock_has_moved_on(tmp_path):
    w = ClockWriter(tmp_path / "clock")
    host = FakeHost(w, step=0.01)  # the world runs at a tenth of real time after the first wall sleep
    r = ClockReader(tmp_path / "clock", wall_sleep=host.sleep, wall_clock=host.clock)
    r.sleep(0.05)
    assert w.now() >= 0.05 - 1e-12
    assert host.sleeps[0] == 0.05 and len(host.sleeps) == 5  # the full interval first, then short polls


def test_a_clock_that_stands_still_raises_and_a_stop_request_ends_the_sleep(tmp_path):
    w = ClockWriter(tmp_path / "clock")
    host = FakeHost(w, step=0.0)
    r = ClockReader(tmp_path / "clock", wall_sleep=host.sleep, wall_clock=host.clock, stall_s=1.0)
    with pytest.raises(ClockStalled, match="stood at 0.000"):
        r.sleep(0.05)
    assert host.t < 1.2
    stop = {"now": False}

    def sleep_then_stop(s: float) -> None:
        host.sleep(s)
        stop["now"] = True

    r = ClockReader(tmp_path / "clock", wall_sleep=sleep_then_stop, wall_clock=host.clock,
                    interrupt=lambda: stop["now"])
    r.sleep(0.05)  # returns although the clock never moved
    assert w.now() == 0.0


def test_the_rate_keeper_ticks_on_the_emulated_clock(tmp_path):
    w = ClockWriter(tmp_path / "clock", epoch_wall_s=500.0)
    host = FakeHost(w, step=0.025)
    r = ClockReader(tmp_path / "clock", wall_sleep=host.sleep, wall_clock=host.clock)
    rate = RateKeeper(20.0, r.monotonic, r.wall, r.sleep)
    ticks = [rate.wait() for _ in range(4)]
    assert [t.now_s for t in ticks] == pytest.approx([0.0, 0.05, 0.10, 0.15])
    assert [t.wall_s - t.now_s for t in ticks] == pytest.approx([500.0] * 4)
    assert rate.missed_deadlines == 0


def test_reads_are_never_torn_while_another_process_writes_fast(tmp_path):
    path = tmp_path / "clock"
    writer = textwrap.dedent(f"""
        import time
        from marlcc.vehicle.simclock import ClockWriter
        w = ClockWriter({str(path)!r}, epoch_wall_s=123.0)
        print("ready", flush=True)
        end = time.monotonic() + 1.5
        t = 0.0
        while time.monotonic() < end:
            t += 0.001
            w.set(t)
    """)
    proc = subprocess.Popen([sys.executable, "-c", writer], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "ready\n"
        r = ClockReader(path)
        last, reads = 0.0, 0
        while proc.poll() is None and reads < 200_000:
            t, epoch = r.read()
            assert epoch == 123.0 and t >= last
            last, reads = t, reads + 1
        assert last > 0.0
    finally:
        proc.kill()
        proc.wait()


def lockstep_fleet(tmp_path, cars: int) -> tuple[Fleet, fleet_mod._RunClock]:
    fleet = Fleet(FleetOptions(cars=cars, run_dir=tmp_path))
    fleet.motors = [SimpleNamespace(last_bytes_s=None) for _ in range(cars)]
    return fleet, fleet_mod._RunClock(start_mono=0.0, world_cpu_start=0.0)


def test_the_world_waits_only_for_a_driving_car_that_has_not_ticked(tmp_path):
    fleet, clock = lockstep_fleet(tmp_path, 3)
    gate = fleet_mod.LOCKSTEP_GATE_PERIODS / 20.0
    m = fleet.motors
    m[1].last_bytes_s = 1.0  # ticked just now
    m[2].last_bytes_s = 1.0 - gate - 0.01  # late
    assert fleet._lockstep_blockers(clock, 1.0) == [2]  # car 0 has not written yet (starting): not waited for
    clock.released[2] = m[2].last_bytes_s  # held the world too long: released ...
    assert fleet._lockstep_blockers(clock, 1.0) == []
    m[2].last_bytes_s = 1.0 - gate - 0.005  # ... until it writes again
    assert fleet._lockstep_blockers(clock, 1.0) == [2] and 2 not in clock.released
    fleet.procs = [SimpleNamespace(poll=lambda: None), SimpleNamespace(poll=lambda: None),
                   SimpleNamespace(poll=lambda: 1)]  # its process ended: never waited for
    assert fleet._lockstep_blockers(clock, 1.0) == []


def test_time_mode_is_checked():
    with pytest.raises(ValueError, match="--time"):
        FleetOptions(time_mode="fast")


def test_a_runtime_refuses_a_missing_clock_and_stamps_its_log_with_the_worlds_time(tmp_path):
    import logging
    import threading

    from marlcc.vehicle.config import ConfigError
    from marlcc.vehicle.runtime import open_clock

    with pytest.raises(ConfigError, match=r"\[loop\] clock_file.*HIL world running"):
        open_clock(str(tmp_path / "none"), threading.Event())
    w = ClockWriter(tmp_path / "clock", epoch_wall_s=1000.0)
    w.set(5.5)
    factory = logging.getLogRecordFactory()
    try:
        open_clock(str(tmp_path / "clock"), threading.Event())
        record = logging.getLogger("marlcc.test").makeRecord("marlcc.test", logging.INFO, "f", 1, "m", (), None)
        assert record.created == pytest.approx(1005.5) and record.msecs == pytest.approx(500.0)
    finally:
        logging.setLogRecordFactory(factory)
