"""Fault injection: parsing (command line and scenario files) and what each kind does to a stream."""

import math
import pathlib

import numpy as np
import pytest

from marlcc.vehicle import config as car_config
from marlcc.vehicle.hil_sim import faults as F
from marlcc.vehicle.hil_sim.fleet import FleetOptions, car_config_dict, parse_setting

SCENARIOS = pathlib.Path(F.__file__).parent / "fault_scenarios"


def injector(*specs: str, width: int = 1, device: str = "ultrasonic.front") -> F.Injector:
    faults = [F.parse_spec(s) for s in specs]
    inj = F.Injector([f for f in faults if f.applies_to(0, device)], device, width, np.random.default_rng(0))
    inj.origin_s = 0.0
    return inj


def test_parse_spec_fields_and_defaults():
    f = F.parse_spec("2.imu=stuck@10-40")
    assert (f.car, f.device, f.kind, f.start_s, f.end_s) == (2, "imu", "stuck", 10.0, 40.0)
    f = F.parse_spec("0.ultrasonic.front=wrong")
    assert f.magnitude == 0.5 and math.isinf(f.end_s)
    f = F.parse_spec("all.link=loss:0.2")
    assert f.car == F.ALL_CARS and f.magnitude == 0.2


@pytest.mark.parametrize("spec, words", [
    ("2.imu", "expected CAR.DEVICE"),
    ("2.gps=off", "device 'gps'"),
    ("2.imu=melted", "kind 'melted'"),
    ("2.imu=intermittent:1.5", "probability"),
    ("1.link=loss@5", "no time window"),
    ("7.imu=off", "0..4"),
    ("1.imu=off@20-10", "start < end"),
])
def test_bad_specs_name_the_problem(spec, words):
    with pytest.raises(F.FaultError, match=words):
        F.parse_spec(spec, cars=5)


def test_shipped_scenarios_load():
    loaded = {p.stem: F.load_scenario(p, cars=5) for p in sorted(SCENARIOS.glob("*.toml"))}
    assert {"imu_stuck", "lossy_links", "sensor_mix"} <= set(loaded)
    (stuck,) = loaded["imu_stuck"]
    assert (stuck.car, stuck.device, stuck.kind, stuck.start_s) == (2, "imu", "stuck", 10.0)
    assert {f.kind for f in loaded["sensor_mix"]} == {"garbage", "intermittent", "slow", "delayed", "wrong"}


def test_scenario_file_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[fault]]\ncar = 1\ndevice = "imu"\nkind = "off"\nstart = 3\n')
    with pytest.raises(F.FaultError, match=r"fault\[0\]\.start: unknown key"):
        F.load_scenario(bad)
    bad.write_text('[[fault]]\ncar = 1\nkind = "off"\n')
    with pytest.raises(F.FaultError, match=r"fault\[0\]\.device: required"):
        F.load_scenario(bad)


def test_ultrasonic_fault_covers_every_mount_and_only_its_car():
    f = F.parse_spec("1.ultrasonic=off")
    assert f.applies_to(1, "ultrasonic.left") and not f.applies_to(0, "ultrasonic.left")
    assert not f.applies_to(1, "imu")


def test_no_fault_before_the_origin_or_outside_the_window():
    inj = injector("0.ultrasonic.front=off@1-2")
    inj.origin_s = math.inf
    assert inj.transform(5.0, np.array([1.0])) is not None  # fleet not up yet
    inj.origin_s = 10.0
    assert inj.transform(10.5, np.array([1.0])) is not None
    assert inj.transform(11.5, np.array([1.0])) is None
    assert inj.transform(12.0, np.array([1.0])) is not None


def test_stuck_freezes_at_onset_and_releases():
    inj = injector("0.ultrasonic.front=stuck@1-2")
    outs = [inj.transform(t, np.array([t]))[0] for t in (0.5, 1.0, 1.5, 1.9, 2.5)]
    assert outs == [0.5, 1.0, 1.0, 1.0, 2.5]


def test_wrong_offsets_the_right_channel():
    inj = injector("0.imu=wrong:0.3", width=9, device="imu")
    out = inj.transform(0.1, np.zeros(9))
    assert out[5] == pytest.approx(0.3) and np.count_nonzero(out) == 1


def test_slow_keeps_one_in_k():
    inj = injector("0.ultrasonic.front=slow:4")
    sent = [inj.transform(0.1 * i, np.array([1.0])) is not None for i in range(40)]
    assert sum(sent) == 10


def test_delayed_returns_the_old_value():
    inj = injector("0.ultrasonic.front=delayed:0.2")
    outs = [inj.transform(0.01 * i, np.array([0.01 * i])) for i in range(100)]
    assert all(o is None for o in outs[:20])
    assert outs[50][0] == pytest.approx(0.30, abs=1e-9)


def test_intermittent_drops_about_p_in_bursts():
    inj = injector("0.ultrasonic.front=intermittent:0.5")
    sent = np.array([inj.transform(0.01 * i, np.array([1.0])) is not None for i in range(20000)])
    assert 0.4 < sent.mean() < 0.6
    windows = 20000 * 0.01 / F.BURST_S
    assert np.count_nonzero(np.diff(sent.astype(int))) <= windows  # whole bursts, not per-sample coin flips


def test_garbage_replaces_bytes_keeping_length():
    inj = injector("0.ultrasonic.front=garbage@1")
    frame = bytes([0xFF, 0x01, 0x02, 0x02])
    assert inj.corrupt(0.5, frame) == frame
    out = [inj.corrupt(1.5, frame) for _ in range(20)]
    assert all(len(o) == 4 for o in out) and any(o != frame for o in out)


def test_link_faults_go_to_the_runtime_receive_path_config():
    faults = (F.parse_spec("all.link=delayed:0.05"), F.parse_spec("1.link=loss:0.25"))
    assert F.link_settings(faults, 1) == {"inject_delay_s": 0.05, "inject_loss": 0.25}
    assert F.link_settings(faults, 0) == {"inject_delay_s": 0.05}
    opts = FleetOptions(cars=2, faults=faults)
    data = car_config_dict(1, opts, 3.0, [7001, 7002, 7003], {"imu": "/dev/pts/1", "motor": "/dev/pts/2",
                                                               "ultrasonic": {"front": "/dev/pts/3"}},
                           "hiltest", pathlib.Path("/tmp"))
    cfg = car_config.from_dict(data)  # the runtime's own schema accepts it
    assert cfg.peers.inject_loss == 0.25 and cfg.peers.inject_delay_s == 0.05
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7002"] and cfg.zenoh.connect == ["tcp/127.0.0.1:7001"]
    assert cfg.car.start_s_m == 3.0 and not cfg.zenoh.multicast


def test_fleet_settings_reach_every_car_config_and_bad_ones_are_refused():
    opts = FleetOptions(cars=2, settings=("safety.beam_lag_max_s=0", "cacc.time_headway_s = 0.8",
                                          'policy.controller="cacc"'))
    data = car_config_dict(0, opts, 1.0, [7001, 7002, 7003], {"imu": "/dev/pts/1", "motor": "/dev/pts/2",
                                                              "ultrasonic": {"front": "/dev/pts/3"}},
                           "hiltest", pathlib.Path("/tmp"))
    cfg = car_config.from_dict(data)
    assert cfg.safety.beam_lag_max_s == 0 and cfg.cacc.time_headway_s == 0.8 and cfg.policy.controller == "cacc"
    assert parse_setting("record.directory=out/x") == ("record", "directory", "out/x")  # a bare word: a string
    for bad in ("safety.beam_lag_max_s", "beam_lag_max_s=0", "safety.=1", "a.b.c=1"):
        with pytest.raises(ValueError, match="SECTION.KEY=VALUE"):
            FleetOptions(cars=2, settings=(bad,))
    unknown = car_config_dict(0, FleetOptions(cars=2, settings=("safety.no_such_key=1",)), 1.0, [7001, 7002, 7003],
                              {"imu": "/dev/pts/1", "motor": "/dev/pts/2"}, "hiltest", pathlib.Path("/tmp"))
    with pytest.raises(car_config.ConfigError, match="no_such_key: unknown key"):
        car_config.from_dict(unknown)
