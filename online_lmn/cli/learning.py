"""``--learning``, shared by ``evaluate --online`` and ``serve``: what the online learner fits
(:class:`~online_lmn.online.OnlineIdentifier`'s ``training``, :mod:`online_lmn.parallel`)."""

from __future__ import annotations

import argparse


def learning_mode(text: str):
    """``auto``, or ``one-step``, ``simulation`` or ``both`` for every network, or ``OUTPUT=MODE[,OUTPUT=MODE...]``
    per output."""
    from ..parallel import TRAININGS  # numpy, imported when the option is given
    if text == "auto" or text in TRAININGS:
        return text
    out = {}
    for item in text.split(","):
        output, sep, mode = item.partition("=")
        if not sep or mode.strip() not in TRAININGS or not output.strip():
            raise argparse.ArgumentTypeError(f"{text!r}: give auto, {', '.join(TRAININGS)}, or OUTPUT=MODE[,...] "
                                             f"(e.g. yaw_rate=both)")
        out[output.strip()] = mode.strip()
    return out


def add_learning_argument(p: argparse.ArgumentParser, note: str = "") -> None:
    p.add_argument("--learning", type=learning_mode, default=None, metavar="MODE",
                   help="what the learner fits: one-step (equation error), simulation (output error: each network "
                        "on its virtual sensor's regressors) or both (two parameter sets, one each way: the one-step "
                        "estimate from the first, the virtual sensor from the second), for every output or per "
                        "output as OUTPUT=MODE[,...]; auto (the default): yaw_rate=both, the others one-step "
                        "(measured; README, 'Online')" + note)
