"""One rule for every file a command writes (``-o``, ``--predictions``, ``--state``, ``--record``, ...):

- an output never overwrites one of the command's inputs (resolved paths are compared, so ``./a.csv``, ``a.csv``
  and a symlink to it are the same file): refused before anything is read or written, the input untouched;
- two outputs of one command are never the same file;
- an output's folder must exist: nothing is created behind the user's back (a typo in a folder name is an error
  naming the option and the folder, not a new directory tree). Folder outputs (``demo --out``, ``fleet -o``) are
  folders the command creates itself, inside an existing parent.

Files are written atomically where the format allows (JSON: a temporary file renamed into place) and with the
permissions of the user's umask.
"""

from __future__ import annotations

from pathlib import Path

from ..exceptions import ConfigurationError


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and a.samefile(b))
    except OSError:
        return False


def check_outputs(inputs: dict, outputs: dict, folders: dict | None = None) -> None:
    """``inputs`` / ``outputs``: option -> path (None or empty: not given). ``folders``: output folders the command
    creates (their parent must exist). Raises ConfigurationError naming the options."""
    ins = {k: Path(v) for k, v in inputs.items() if v}
    outs = {k: Path(v) for k, v in outputs.items() if v}
    dirs = {k: Path(v) for k, v in (folders or {}).items() if v}
    for opt, path in {**outs, **dirs}.items():
        if str(path) == "-":  # the Unix habit; it would make a file named '-'
            raise ConfigurationError(f"{opt} -: standard output is not one of this command's outputs (it prints its "
                                     "summary there): give a file name")
    for opt, path in outs.items():
        for iopt, ipath in ins.items():
            if _same(path, ipath):
                raise ConfigurationError(f"{opt} {path}: that is the input {iopt} {ipath}; refusing to overwrite it")
        if path.is_dir():
            raise ConfigurationError(f"{opt} {path}: is a folder, not a file")
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise ConfigurationError(f"{opt} {path}: folder {parent} does not exist (create it first)")
    names = list(outs.items())
    for i, (a, pa) in enumerate(names):
        for b, pb in names[i + 1:]:
            if _same(pa, pb):
                raise ConfigurationError(f"{a} and {b} are the same file {pa}")
    for opt, path in dirs.items():
        if path.exists() and not path.is_dir():
            raise ConfigurationError(f"{opt} {path}: exists and is not a folder")
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise ConfigurationError(f"{opt} {path}: folder {parent} does not exist (create it first)")
        for iopt, ipath in ins.items():
            if _same(path, ipath):
                raise ConfigurationError(f"{opt} {path}: that is the input {iopt}")
