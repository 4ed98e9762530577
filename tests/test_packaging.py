"""The installed package carries its data: the DBC and the signal maps live in the repository's top-level dbc/
folder (real files, no symlinks) and a wheel installs them as online_lmn.dbc."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_dbc_folder_holds_real_files():
    for rel in ("dbc/vehicle_dynamics.dbc", "dbc/maps/identity.toml", "dbc/maps/toyota_rav4.toml"):
        p = ROOT / rel
        assert p.is_file() and not p.is_symlink(), rel
    from online_lmn.canbus.database import load_dbc
    from online_lmn.canbus.signal_map import load_signal_map
    assert len(load_dbc(ROOT / "dbc" / "vehicle_dynamics.dbc").messages) == 5  # the README's path works
    assert load_signal_map(ROOT / "dbc" / "maps" / "toyota_rav4.toml").name == "toyota_rav4"


def test_a_non_editable_wheel_install_ships_the_dbc_and_maps(tmp_path):
    pytest.importorskip("setuptools")
    import shutil
    src = tmp_path / "src"  # a copy: building in place would leave build/ in the repository
    for name in ("pyproject.toml", "README.md", "lmn_replay.py"):
        shutil.copy(ROOT / name, src / name) if src.exists() else (src.mkdir(), shutil.copy(ROOT / name, src / name))
    for name in ("online_lmn", "replay", "dbc"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                            "-q", "-w", str(wheels)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("online_lmn-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"online_lmn/dbc/vehicle_dynamics.dbc", "online_lmn/dbc/maps/identity.toml",
            "online_lmn/dbc/maps/toyota_rav4.toml", "online_lmn/data/default.csv.gz", "lmn_replay.py",
            "replay/cli.py"} <= names
    target = tmp_path / "site"
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                           str(wheel)], capture_output=True, text=True, timeout=600)
    assert inst.returncode == 0, inst.stderr[-2000:]
    code = ("import online_lmn\n"
            "from online_lmn.canbus.database import default_dbc_path, load_dbc\n"
            "from online_lmn.canbus.signal_map import load_signal_map\n"
            "assert str(default_dbc_path()).startswith(sys.argv[1]), default_dbc_path()\n"
            "print(len(load_dbc().messages), load_signal_map('toyota_rav4').name, online_lmn.__file__)\n")
    out = subprocess.run([sys.executable, "-c", "import sys\n" + code, str(target)], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path, env={"PYTHONPATH": str(target), "PATH": ""})
    assert out.returncode == 0, out.stderr[-2000:]
    n, name, where = out.stdout.split()
    assert n == "5" and name == "toyota_rav4" and where.startswith(str(target))
    launch = subprocess.run([sys.executable, "-c", "import sys, lmn_replay; sys.exit(lmn_replay.main(['--version']))"],
                            capture_output=True, text=True, timeout=120, cwd=tmp_path,
                            env={"PYTHONPATH": str(target), "PATH": ""})
    assert launch.returncode == 0 and launch.stdout.startswith("lmn-replay"), launch.stderr[-2000:]


def test_online_lmn_never_imports_the_replay_daemon():
    """The daemon depends on the library, never the other way round (the launcher ``lmn_replay`` stands apart)."""
    import ast
    found = []
    for path in sorted((ROOT / "online_lmn").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                      if n == "replay" or n.startswith("replay.")]
    assert not found, found


def test_no_module_reads_another_objects_private_attributes():
    """``obj._name`` only on ``self`` / ``cls`` / ``super()``: what crosses an object's boundary is its public
    interface."""
    import ast
    found = []
    for path in sorted([*(ROOT / "online_lmn").rglob("*.py"), *(ROOT / "replay").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))
                    and not (isinstance(node.value, ast.Call) and ast.unparse(node.value) == "super()")):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} {ast.unparse(node)}")
    assert not found, found
