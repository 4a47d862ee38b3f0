"""The car's side stays torch-free, and every console script answers --help."""

import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_vehicle_and_shared_import_without_torch():
    code = (
        "import pkgutil, importlib, sys\n"
        "import marlcc.shared, marlcc.vehicle\n"
        "for pkg in (marlcc.shared, marlcc.vehicle):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_the_car_runtime_imports_with_matplotlib_blocked():
    """matplotlib is for plotting paths only (`marlcc-hil ... --plot`, the trainer): every car-side and shared
    module, the HIL emulator included, imports with it made unimportable."""
    code = (
        "import importlib, importlib.abc, pkgutil, sys\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'matplotlib':\n"
        "            raise ImportError(f'{name} is blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import marlcc.shared, marlcc.vehicle\n"
        "for pkg in (marlcc.shared, marlcc.vehicle):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "print(sorted(m for m in sys.modules if m.startswith('matplotlib')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_no_torch_import_in_car_side_sources():
    pattern = re.compile(r"^\s*(import torch|from torch)", re.MULTILINE)
    offenders = [str(p) for folder in ("shared", "vehicle") for p in (ROOT / folder).rglob("*.py")
                 if pattern.search(p.read_text())]
    assert offenders == []


@pytest.mark.parametrize("script, words", [
    ("marlcc-vehicle", ["probe", "replay"]),
    ("marlcc-train", ["train", "evaluate", "plot", "export"]),
    ("marlcc-hil", ["fleet"]),
])
def test_console_scripts_answer_help(script, words):
    exe = pathlib.Path(sys.executable).parent / script
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for w in words:
        assert w in out.stdout
