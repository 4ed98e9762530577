"""The CAN replay daemon: plays a recorded drive onto a bus in real time (or faster), built from python-can's own
parts: ``can.LogReader`` reads the log, ``can.MessageSync`` paces it, a ``can.Bus`` sends it."""

from .daemon import ReplayDaemon, load_source

__online_lmn__ = True  # marks this ``replay`` as online_lmn's (PyPI has an unrelated one): lmn-replay checks it

__all__ = ["ReplayDaemon", "load_source"]
