"""The ``lmn-replay`` command's launcher: our ``replay`` package, or a clear message when another one shadows it.

PyPI has an unrelated distribution named ``replay``; installed in the same environment (or a ``replay`` folder on
``sys.path``), it would hide ours and ``lmn-replay`` would die with an obscure import error. The launcher is a
module of its own, beside ``online_lmn`` and ``replay``, because the check must run before ``replay`` is imported
and ``online_lmn`` does not depend on the daemon (the daemon depends on it).
"""

from __future__ import annotations

import sys


def main(argv=None) -> int:
    try:
        import replay
    except ImportError as err:
        print(f"error: the replay daemon cannot be imported ({err}); reinstall online-lmn", file=sys.stderr)
        return 2
    if getattr(replay, "__online_lmn__", False) is not True:
        where = getattr(replay, "__file__", None) or list(getattr(replay, "__path__", []))
        print(f"error: the module 'replay' found at {where} is not online_lmn's replay daemon (another "
              f"distribution named 'replay' shadows it?): uninstall that one, or run this command from another "
              f"environment", file=sys.stderr)
        return 2
    from replay.cli import main as replay_main
    return replay_main(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
