"""Tracks from TOML files (`shared.track_file`): the shipped files, the one-line errors, and the places that
take a file wherever a map name is asked for (the car's config, the HIL world, the trainer's testbed)."""

import math

import numpy as np
import pytest

from marlcc.shared import track as T
from marlcc.shared.track_file import TRACKS_DIR, TrackFileError, load_track, parse_track


@pytest.mark.parametrize("name", ["testbed", "ring"])
def test_the_shipped_files_are_the_built_in_maps(name):
    built_in, from_file = T.by_name(name), load_track(TRACKS_DIR / f"{name}.toml")
    assert from_file.name == name and from_file.closed and from_file.source.endswith(f"{name}.toml")
    assert from_file.lane_width_m == built_in.lane_width_m and from_file.wall_step_m == built_in.wall_step_m
    np.testing.assert_allclose(from_file.segments, built_in.segments, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose((*from_file.start_xy, from_file.start_heading_rad),
                               (*built_in.start_xy, built_in.start_heading_rad), atol=1e-12)
    np.testing.assert_allclose(np.reshape(from_file.conflict_points, -1), np.reshape(built_in.conflict_points, -1),
                               atol=1e-9)


def test_the_example_layout_closes_without_a_crossing():
    oval = T.by_name(str(TRACKS_DIR / "oval_chicane.toml"))
    assert oval.name == "oval_chicane" and oval.conflict_points == ()
    assert oval.length_m == pytest.approx(0.5 + 4 * 1.5 * math.pi / 6 + 0.5 + 2 * math.pi * 1.2 + 4.0)
    x, y, heading = oval.to_world(np.array([oval.length_m - 1e-9]), np.zeros(1))
    assert (float(x[0]), float(y[0])) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert np.abs(np.diff(T.start_grid(oval, 5))).min() == pytest.approx(oval.length_m / 5)


BASE = {"name": "t", "lane_width_m": 0.6, "closed": False, "segments": [{"line_m": 1.0}]}


@pytest.mark.parametrize("change, message", [
    ({"lane_width_m": None}, "lane_width_m is missing"),
    ({"lane_width_m": -1.0}, "lane_width_m: must be > 0"),
    ({"lanes": 2}, "unknown key 'lanes'"),
    ({"segments": []}, "segments: expected a non-empty list"),
    ({"segments": [{"line_m": 1.0, "arc_deg": 10}]}, r"segments\[0\]: give either line_m, or arc_radius_m"),
    ({"segments": [{"arc_radius_m": 0.2, "arc_deg": 90}]}, r"segments\[0\]\.arc_radius_m: must exceed half the lane"),
    ({"segments": [{"arc_radius_m": 1.0, "arc_deg": 400}]}, r"arc_deg: must be in \[-360, 360\]"),
    ({"segments": [{"line_m": "far"}]}, r"segments\[0\]\.line_m: expected a number, got 'far'"),
    ({"closed": True}, "closed track does not close: the last segment ends 100.0 cm"),
    ({"grid_s_m": [0.0, 2.0]}, r"grid_s_m\[1\]: 2 is not on the track"),
    ({"start": {"x": 1}}, "start: expected"),
])
def test_a_bad_file_is_one_line_naming_the_key(change, message):
    data = {**BASE, **change}
    data = {k: v for k, v in data.items() if v is not None}
    with pytest.raises(TrackFileError, match=message) as err:
        parse_track(data, "lab.toml")
    assert "\n" not in str(err.value) and str(err.value).startswith("lab.toml: ")


def test_a_file_that_is_not_there_or_not_toml(tmp_path):
    with pytest.raises(TrackFileError, match="cannot read"):
        T.by_name(str(tmp_path / "nothing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(TrackFileError, match="not TOML"):
        load_track(bad)


def test_the_grid_of_a_file_places_the_cars(tmp_path):
    path = tmp_path / "lab.toml"
    text = (TRACKS_DIR / "oval_chicane.toml").read_text().replace('wall_step_m = 0.1',
                                                                  'wall_step_m = 0.1\ngrid_s_m = [1, 2, 3]')
    path.write_text(text)
    lab = load_track(path)
    assert T.start_grid(lab, 3).tolist() == [1.0, 2.0, 3.0]
    assert len(T.start_grid(lab, 5)) == 5 and T.start_grid(lab, 5)[0] == 0.0  # too few places: evenly spaced
    from marlcc.vehicle.hil_sim.world import World, WorldConfig

    assert World(lab, WorldConfig(cars=3, seed=0)).grid_s.tolist() == [1.0, 2.0, 3.0]


def test_a_car_config_and_the_trainer_take_a_track_file(tmp_path):
    from marlcc.trainer.scenarios.testbed import Testbed
    from marlcc.vehicle.config import ConfigError, from_dict

    oval = str(TRACKS_DIR / "oval_chicane.toml")
    devices = {"imu": "/dev/null", "motor": "/dev/null"}
    cfg = from_dict({"car": {"track": oval}, "devices": devices})
    assert cfg.track_map.name == "oval_chicane"
    with pytest.raises(ConfigError, match="car.track: .*cannot read"):
        from_dict({"car": {"track": str(tmp_path / "gone.toml")}, "devices": devices})
    with pytest.raises(ConfigError, match="car.track: unknown map 'oval'"):
        from_dict({"car": {"track": "oval"}, "devices": devices})
    sc = Testbed(track=oval)
    assert sc.routes[0].name == "oval_chicane" and sc.conflicts == ()


def test_plot_track_command(tmp_path, capsys):
    from marlcc.trainer import cli

    out = tmp_path / "oval.png"
    assert cli.main(["plot-track", str(TRACKS_DIR / "oval_chicane.toml"), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000 and "0 crossing(s)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="unknown track"):
        cli.main(["plot-track", "oval"])
