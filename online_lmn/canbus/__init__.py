"""The CAN edge: DBC codecs with alive counter and CRC, signal maps, the python-can listener that forms 10 Hz
ticks, and the in-vehicle service. Nothing in the numeric core imports this package."""

from .adapter import Tick, TickAdapter
from .database import LMNCodec, load_dbc
from .service import IdentifierService
from .signal_map import SignalMap, load_signal_map

__all__ = ["TickAdapter", "Tick", "LMNCodec", "load_dbc", "SignalMap", "load_signal_map", "IdentifierService"]
