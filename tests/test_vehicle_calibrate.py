"""`marlcc-vehicle calibrate`: the pulse prompts, the calibration arithmetic, and the command on a pty Maestro."""

import math
import os
import select
import threading
import time

import pytest

from marlcc.vehicle import calibrate as cal
from marlcc.vehicle import cli
from marlcc.vehicle.config import CalibrationSection, ServoCalibration, load_config, write_config
from marlcc.vehicle.drivers.maestro import MaestroParser


def test_parse_nudge():
    assert cal.parse_nudge("", 1500) is None and cal.parse_nudge("  ", 1500) is None
    assert cal.parse_nudge("+20", 1500) == 1520 and cal.parse_nudge("-5", 1500) == 1495
    assert cal.parse_nudge("1600", 1500) == 1600 and cal.parse_nudge("9000", 1500) == cal.PULSE_RANGE_US[1]
    with pytest.raises(cal.Aborted):
        cal.parse_nudge("q", 1500)
    for bad in ("left", "nan", "+inf"):
        with pytest.raises(ValueError):
            cal.parse_nudge(bad, 1500)


def test_steering_and_throttle_arithmetic():
    st = cal.steering(0, 1510, 1110, 1950, math.radians(25), math.radians(27))  # left: smaller pulse
    assert st.us_per_unit == pytest.approx(0.5 * (-400 / math.radians(25) - 440 / math.radians(27)))
    assert (st.neutral_us, st.min_us, st.max_us) == (1510, 1110, 1950)
    cal_st = st.to_maestro()
    assert cal_st.pulse_us(0.1) < 1510 < cal_st.pulse_us(-0.1)  # left + -> the left side's pulses
    assert cal_st.pulse_us(math.radians(25)) == 1110  # the mean slope overshoots the left stop: clamped there
    assert cal_st.pulse_us(-math.radians(27)) == pytest.approx(1510 - st.us_per_unit * math.radians(27))
    with pytest.raises(ValueError, match="either side"):
        cal.steering(0, 1500, 1900, 1800, 0.4, 0.4)
    old = ServoCalibration(channel=1, neutral_us=1500, us_per_unit=200, min_us=1000, max_us=2000)
    th = cal.throttle(1480, 1580, 0.5, 1800, old)
    assert (th.channel, th.neutral_us, th.us_per_unit, th.min_us, th.max_us) == (1, 1480, 200, 1000, 1800)
    reversed_esc = cal.throttle(1500, 1400, 0.5, 1200, old)  # forward is the smaller pulse
    assert (reversed_esc.us_per_unit, reversed_esc.min_us, reversed_esc.max_us) == (-200, 1200, 2000)
    with pytest.raises(ValueError, match="forward side"):
        cal.throttle(1500, 1600, 0.5, 1400, old)


def scripted(answers):
    queue = list(answers)

    def ask(prompt):
        if not queue:
            raise EOFError
        return queue.pop(0)

    return ask


# centre -10 us; left stop set to 1900, 25 deg; right stop 1100 (Enter: the model's angle); ESC neutral +10;
# probe +50 from neutral + 50, 0.6 m/s; top 1800
ANSWERS = ["-10", "", "1900", "", "25", "1100", "", "", "+10", "", "+50", "", "0.6", "1800", ""]


def test_the_walk_through_from_scripted_answers():
    sent = []
    old = CalibrationSection(steering=ServoCalibration(channel=0, us_per_unit=1000.0),
                             throttle=ServoCalibration(channel=1, us_per_unit=200.0))
    new = cal.run(cal.Session(lambda ch, us: sent.append((ch, us)), scripted(ANSWERS), lambda text: None), old,
                  max_steer_rad=0.45)
    assert new.steering.neutral_us == 1490 and (new.steering.min_us, new.steering.max_us) == (1100, 1900)
    assert new.steering.us_per_unit == pytest.approx(0.5 * (410 / math.radians(25) + 390 / 0.45))
    assert new.throttle.neutral_us == 1510 and new.throttle.us_per_unit == pytest.approx(100 / 0.6)
    assert new.throttle.max_us == 1800 and new.throttle.min_us == 1000
    assert (1, 1610) in sent and sent[-1] == (1, 1510)  # the probe pulse was sent; the ESC ends at neutral
    with pytest.raises(cal.Aborted):  # q at any prompt, or the input ending, writes nothing
        cal.run(cal.Session(lambda ch, us: None, scripted(["", "q"]), lambda text: None), old, 0.45)
    with pytest.raises(cal.Aborted):
        cal.run(cal.Session(lambda ch, us: None, scripted(["", ""]), lambda text: None), old, 0.45)


def test_calibrate_command_on_a_pty_maestro(tmp_path):
    """The command opens the Maestro's port, sends the pulses, ends with both channels neutral, and rewrites
    the config (the old one kept as .bak)."""
    master, slave = os.openpty()
    got, stop = [], threading.Event()
    parser = MaestroParser()

    def read():
        while not stop.is_set():
            if not select.select([master], [], [], 0.05)[0]:
                continue
            try:
                data = os.read(master, 256)
            except OSError:
                return
            got.extend(parser.feed(data))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    config = tmp_path / "car.toml"
    example = load_config(os.path.join(os.path.dirname(cli.__file__), "car.example.toml"))
    write_config(example, config)
    said = []
    def last_targets():
        return {channel: target for channel, target in list(got)}  # the latest target of each channel

    try:
        rc = cli.calibrate(["--config", str(config), "--port", os.ttyname(slave)], ask=scripted(ANSWERS),
                           say=said.append)
        deadline = time.monotonic() + 3.0  # let the reader drain the pty before it closes
        while last_targets() != {0: 4 * 1490, 1: 4 * 1510} and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        stop.set()
        reader.join(timeout=2.0)
        os.close(slave)
        os.close(master)
    assert not reader.is_alive() and rc == 0 and said[-1] == f"wrote {config}"
    new = load_config(config)
    assert new.calibration.steering.neutral_us == 1490 and new.calibration.throttle.neutral_us == 1510
    assert load_config(tmp_path / "car.toml.bak").calibration == example.calibration
    assert last_targets() == {0: 4 * 1490, 1: 4 * 1510}
    assert (1, 4 * 1610) in got  # the ESC probe pulse went out


def test_calibrate_command_aborted_leaves_the_config(tmp_path):
    master, slave = os.openpty()
    config = tmp_path / "car.toml"
    write_config(load_config(os.path.join(os.path.dirname(cli.__file__), "car.example.toml")), config)
    before = config.read_text()
    try:
        rc = cli.calibrate(["--config", str(config), "--port", os.ttyname(slave)], ask=scripted(["q"]),
                           say=lambda text: None)
    finally:
        os.close(slave)
        os.close(master)
    assert rc == 1 and config.read_text() == before and not (tmp_path / "car.toml.bak").exists()
    assert cli.calibrate(["--config", str(config), "--port", str(tmp_path / "nothing")]) == 2
