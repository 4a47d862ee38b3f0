"""The car as a systemd service: the unit `install-service` writes, and the sd_notify messages of the loop
(READY=1 once the guard has left "starting", WATCHDOG=1 from the tick, STOPPING=1 on close) on a fake
$NOTIFY_SOCKET, from a Notifier, an in-process runtime and a `marlcc-vehicle` process."""

import configparser
import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from marlcc.vehicle import cli
from marlcc.vehicle.config import write_config
from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
from marlcc.vehicle.service import Notifier, ServiceSpec, exec_arg, render_unit

pytestmark = pytest.mark.timeout(120)
EXAMPLE = Path(__file__).resolve().parents[1] / "vehicle" / "car.example.toml"
SCRIPT = Path(os.path.abspath(sys.executable)).parent / "marlcc-vehicle"


def parse_unit(text: str) -> configparser.ConfigParser:
    """The unit as sections of keys (strict: a key given twice is an error)."""
    unit = configparser.ConfigParser(interpolation=None)
    unit.optionxform = str  # systemd keys are case-sensitive
    unit.read_string(text)
    return unit


@contextlib.contextmanager
def notify_socket(tmp_path: Path, abstract: bool) -> Iterator[tuple[socket.socket, str]]:
    """A bound unix datagram socket standing in for systemd's, and the NOTIFY_SOCKET value naming it."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        if abstract:
            name = f"@marlcc-test-{os.getpid()}-{secrets.token_hex(4)}"
            sock.bind(b"\0" + name[1:].encode())
        else:
            name = str(tmp_path / "notify")
            sock.bind(name)
        sock.setblocking(False)
        yield sock, name
    finally:
        sock.close()


def received(sock: socket.socket) -> list[str]:
    """The datagrams queued on `sock` now."""
    out = []
    for _ in range(10_000):
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            break
    return out


def test_the_unit_is_a_notify_service_with_watchdog_restart_limits_and_a_clean_stop():
    spec = ServiceSpec(3, SCRIPT, Path("/home/pi/my car/car.toml"), user="pi", watchdog_s=4.0)
    unit = parse_unit(render_unit(spec))
    s = unit["Service"]
    assert s["Type"] == "notify" and s["WatchdogSec"] == "4s" and s["Restart"] == "on-failure"
    assert s["KillSignal"] == "SIGTERM" and float(s["TimeoutStopSec"].removesuffix("s")) > 0
    assert float(s["RestartSec"].removesuffix("s")) > 0 and s["User"] == "pi"
    assert s["ExecStart"] == f'{SCRIPT} --id 3 --config "/home/pi/my car/car.toml"'
    assert s["WorkingDirectory"] == "/home/pi/my car"
    assert unit["Unit"]["StartLimitIntervalSec"] == "120s" and unit["Unit"]["StartLimitBurst"] == "5"
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    assert "User" not in parse_unit(render_unit(ServiceSpec(3, SCRIPT, Path("/c.toml"))))["Service"]


@pytest.mark.parametrize("kw, why", [
    ({"config": Path("car.toml")}, "absolute"),
    ({"executable": Path("bin/marlcc-vehicle")}, "absolute"),
    ({"watchdog_s": 0.5}, "at least 1 s"),
    ({"car_id": 70000}, "0..65535"),
])
def test_a_bad_service_spec_is_refused_saying_why(kw, why):
    with pytest.raises(ValueError, match=why):
        ServiceSpec(**{"car_id": 3, "executable": SCRIPT, "config": Path("/c.toml"), **kw})


@pytest.mark.parametrize("arg, quoted", [
    ("/home/pi/car.toml", "/home/pi/car.toml"),
    ("/home/pi/my car.toml", '"/home/pi/my car.toml"'),
    ("/srv/100%/car.toml", "/srv/100%%/car.toml"),
    ("/srv/$HOME/car.toml", "/srv/$$HOME/car.toml"),
    ('/srv/a"b c', '"/srv/a\\"b c"'),
])
def test_exec_start_arguments_are_quoted_and_escaped(arg, quoted):
    assert exec_arg(arg) == quoted


def install(tmp_path: Path, *extra: str) -> int:
    return cli.main(["install-service", "--id", "3", "--config", str(tmp_path / "my car" / "car.toml"),
                     "--out", str(tmp_path / "units"), *extra])


@pytest.fixture
def config_dir(tmp_path: Path) -> Path:
    (tmp_path / "my car").mkdir()
    (tmp_path / "units").mkdir()
    shutil.copy(EXAMPLE, tmp_path / "my car" / "car.toml")
    return tmp_path


def test_install_service_writes_the_unit_refuses_to_overwrite_and_force_overwrites(config_dir, capsys):
    unit_file = config_dir / "units" / "marlcc-vehicle-3.service"
    assert install(config_dir, "--user", "pi", "--watchdog-s", "6") == 0
    out = capsys.readouterr().out
    assert f"wrote {unit_file}" in out
    assert "systemctl daemon-reload && sudo systemctl enable --now marlcc-vehicle-3.service" in out
    service = parse_unit(unit_file.read_text())["Service"]
    assert service["ExecStart"] == f'{SCRIPT} --id 3 --config "{config_dir}/my car/car.toml"'
    assert service["WatchdogSec"] == "6s" and service["User"] == "pi"

    unit_file.write_text("# edited by hand\n")
    assert install(config_dir) == 2
    assert "exists: kept (--force overwrites it)" in capsys.readouterr().err
    assert unit_file.read_text() == "# edited by hand\n"
    assert install(config_dir, "--force") == 0
    service = parse_unit(unit_file.read_text())["Service"]
    assert service["WatchdogSec"] == "5s" and "User" not in service


def test_install_service_refuses_a_missing_config(config_dir, capsys):
    (config_dir / "my car" / "car.toml").unlink()
    assert install(config_dir) == 2
    assert "not found" in capsys.readouterr().err
    assert not (config_dir / "units" / "marlcc-vehicle-3.service").exists()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not on PATH")
def test_systemd_analyze_verifies_the_written_unit(config_dir):
    assert install(config_dir, "--user", "pi") == 0
    unit_file = config_dir / "units" / "marlcc-vehicle-3.service"
    res = subprocess.run(["systemd-analyze", "verify", str(unit_file)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and unit_file.name not in res.stderr, res.stderr


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_the_notifier_sends_ready_watchdog_at_half_the_period_and_stopping(tmp_path, abstract):
    with notify_socket(tmp_path, abstract) as (sock, name):
        notifier = Notifier.from_environment({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "1000000",
                                              "WATCHDOG_PID": "1234"}, pid=1234)
        notifier.ready()
        for k in range(21):  # 2 s of 10 Hz ticks: pings at 0, 0.5, 1.0, 1.5 and 2.0 s
            notifier.alive(k / 10)
        notifier.ready()
        notifier.stopping()
        notifier.stopping()
        assert received(sock) == ["READY=1", *["WATCHDOG=1"] * 5, "STOPPING=1"]


@pytest.mark.parametrize("environ", [
    {},
    {"WATCHDOG_USEC": "1000000"},
    {"NOTIFY_SOCKET": "vsock:2:1234"},
])
def test_without_a_notify_socket_the_notifier_sends_nothing(environ):
    notifier = Notifier.from_environment(environ, pid=1)
    notifier.ready()
    notifier.alive(0.0)
    notifier.stopping()
    assert notifier.address is None and notifier.sent == {} and notifier.errors == 0


def test_watchdog_pings_only_for_the_process_systemd_watches(tmp_path):
    with notify_socket(tmp_path, abstract=False) as (sock, name):
        notifier = Notifier.from_environment({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "1000000",
                                              "WATCHDOG_PID": "99"}, pid=1234)
        notifier.alive(0.0)
        notifier.ready()
        assert notifier.watchdog_period_s is None and received(sock) == ["READY=1"]


def test_a_notify_socket_that_is_gone_is_counted_and_survived(tmp_path):
    notifier = Notifier(str(tmp_path / "nobody-listens"), watchdog_period_s=0.5)
    notifier.ready()
    notifier.alive(0.0)
    notifier.alive(1.0)
    assert notifier.errors == 3 and notifier.sent == {}


def test_the_runtime_is_ready_once_the_guard_leaves_starting_pings_from_its_ticks_and_says_stopping(tmp_path):
    from marlcc.vehicle.runtime import Runtime

    world = LoopbackWorld([0.5], seed=7).start()
    try:
        cfg = world.config(world.cars[0], zenoh={"listen": ["tcp/127.0.0.1:27591"]}, record={"enabled": False})
        with notify_socket(tmp_path, abstract=False) as (sock, name):
            notifier = Notifier.from_environment({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "400000"}, pid=1)
            rt = Runtime(cfg, notifier=notifier).open()
            ticks = []  # (guard state, what systemd heard during that tick)
            try:
                for _ in range(60):  # 3 s at 20 Hz: the devices need about one 1 s rate window
                    ticks.append((rt.tick(rt.rate.wait()).state, received(sock)))
            finally:
                rt.close()
            after_close = received(sock)
    finally:
        world.close()
    first_up = next(i for i, (state, _) in enumerate(ticks) if state != "starting")
    assert first_up >= 5 and all(state == "starting" for state, _ in ticks[:first_up])
    heard = [m for _, msgs in ticks for m in msgs]
    assert "READY=1" in ticks[first_up][1] and heard.count("READY=1") == 1
    pings = heard.count("WATCHDOG=1")  # every 0.2 s of 3 s (ticks may run late on a loaded machine, not early)
    assert 5 <= pings <= 16 and "WATCHDOG=1" in heard[heard.index("READY=1"):]
    assert after_close == ["STOPPING=1"]


def test_a_car_process_under_a_notify_socket_is_ready_pings_and_stops_on_sigterm(tmp_path):
    world = LoopbackWorld([0.5], seed=8).start()
    try:
        cfg = world.config(world.cars[0], zenoh={"listen": ["tcp/127.0.0.1:27592"]}, record={"enabled": False})
        path = write_config(cfg, tmp_path / "car.toml")
        with notify_socket(tmp_path, abstract=True) as (sock, name):
            env = {**os.environ, "NOTIFY_SOCKET": name, "WATCHDOG_USEC": "1000000"}
            proc = subprocess.Popen([sys.executable, "-m", "marlcc.vehicle.cli", "--config", str(path)], env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                heard: list[str] = []
                deadline = time.monotonic() + 30.0
                while (not up_and_pinging(heard)) and proc.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.05)
                    heard += received(sock)
                proc.send_signal(signal.SIGTERM)
                _, err = proc.communicate(timeout=15)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.communicate()
            heard += received(sock)
    finally:
        world.close()
    assert proc.returncode == 0, err
    assert up_and_pinging(heard) and heard.count("READY=1") == 1 and heard[-1] == "STOPPING=1", heard


def up_and_pinging(heard: list[str]) -> bool:
    """READY=1 came, and a WATCHDOG=1 after it."""
    return "READY=1" in heard and "WATCHDOG=1" in heard[heard.index("READY=1"):]


def test_udev_rules_name_every_device_the_example_config_uses():
    """`vehicle/deploy/99-marlcc.rules` gives each serial device one stable /dev/marlcc-* name, and the example
    config uses exactly those names (a renamed rule or port shows up here, not on the car)."""
    import re

    from marlcc.vehicle.config import load_config

    rules = (EXAMPLE.parent / "deploy" / "99-marlcc.rules").read_text().splitlines()
    links, uarts = [], []
    for line in (r for r in rules if r.strip() and not r.lstrip().startswith("#")):
        keys = dict(re.fullmatch(r'([A-Z_]+(?:\{\w+\})?)(==|\+=|=)"([^"]*)"', item.strip()).group(1, 3)
                    for item in line.split(", "))
        assert keys["SUBSYSTEM"] == "tty" and keys["GROUP"] == "dialout" and keys["MODE"] == "0660", line
        links.append(keys["SYMLINK"])
        if "KERNELS" in keys:
            uarts.append(keys["KERNELS"])
    assert len(set(links)) == len(links) == 8 and all(name.startswith("marlcc-") for name in links)
    assert len(set(uarts)) == 5  # one PL011 per range finder
    cfg = load_config(EXAMPLE)
    ports = [cfg.devices.imu, cfg.devices.motor, cfg.devices.relay, *cfg.devices.ultrasonic.values()]
    assert sorted(ports) == sorted(f"/dev/{name}" for name in links)
