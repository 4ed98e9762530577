"""End-to-end protection of our messages: a 4-bit alive counter and a CRC-8.

CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no reflection; the CRC of AUTOSAR E2E
profile 1), computed over the message's 16-bit data ID (little-endian) followed by payload bytes 0-6; the CRC
itself is byte 7. The data ID is the message's frame id *in the DBC*, so remapping frame ids on a car's bus does
not change the CRC, while a frame copied onto another message's id fails it.
"""

from __future__ import annotations

__all__ = ["crc8_j1850", "e2e_crc", "counter_step_ok", "counter_check", "COUNTER_MODULO", "MAX_DELTA_COUNTER"]

COUNTER_MODULO = 16
MAX_DELTA_COUNTER = 2
"""Largest accepted counter step (AUTOSAR E2E profile 1's ``MaxDeltaCounter``): 2 tolerates one lost frame."""


def _table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _table()


def crc8_j1850(data: bytes, init: int = 0xFF) -> int:
    """CRC-8 SAE J1850 of ``data``; ``crc8_j1850(b"123456789") == 0x4B`` (the standard check value)."""
    crc = init
    for b in data:
        crc = _TABLE[crc ^ b]
    return crc ^ 0xFF


def e2e_crc(data_id: int, payload: bytes) -> int:
    """CRC of a frame: over the data ID's two bytes and payload bytes 0-6."""
    crc = 0xFF
    for b in (data_id & 0xFF, (data_id >> 8) & 0xFF):
        crc = _TABLE[crc ^ b]
    for b in payload[:7]:
        crc = _TABLE[crc ^ b]
    return crc ^ 0xFF


def counter_check(previous: int | None, current: int, max_delta: int = MAX_DELTA_COUNTER) -> tuple[str, int]:
    """The AUTOSAR E2E profile 1 sequence check: ``(status, lost)``, ``lost`` the frames missing in between.

    ``"ok"``: the first frame, or a step of 1 .. ``max_delta`` (``lost = step - 1``, "OK, some lost");
    ``"repeated"``: the same counter again (a duplicate: not new data); ``"wrong_sequence"``: a jump beyond
    ``max_delta`` (``lost = step - 1`` frames, or a resynchronisation).
    """
    if previous is None:
        return "ok", 0
    step = (current - previous) % COUNTER_MODULO
    if step == 0:
        return "repeated", 0
    return ("ok" if step <= max_delta else "wrong_sequence"), step - 1


def counter_step_ok(previous: int | None, current: int, max_delta: int = MAX_DELTA_COUNTER) -> bool:
    """True when ``current`` follows ``previous`` by 1 .. ``max_delta`` (modulo 16), or there is no previous."""
    return counter_check(previous, current, max_delta)[0] == "ok"
