"""The CAN replay daemon: plays a recorded drive onto a bus in real time (or faster), built from python-can's own
parts: ``can.LogReader`` reads the log, ``can.MessageSync`` paces it, a ``can.Bus`` sends it."""

from .daemon import ReplayDaemon, load_source

__all__ = ["ReplayDaemon", "load_source"]
