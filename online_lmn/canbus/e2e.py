"""End-to-end protection of our messages: a 4-bit alive counter and a CRC-8.

CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no reflection; the CRC of AUTOSAR E2E
profile 1), computed over the message's 16-bit data ID (little-endian) followed by payload bytes 0-6; the CRC
itself is byte 7. The data ID is the message's frame id *in the DBC*, so remapping frame ids on a car's bus does
not change the CRC, while a frame copied onto another message's id fails it.
"""

from __future__ import annotations

__all__ = ["crc8_j1850", "e2e_crc", "counter_step_ok", "COUNTER_MODULO"]

COUNTER_MODULO = 16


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


def counter_step_ok(previous: int | None, current: int) -> bool:
    """True when ``current`` follows ``previous`` by exactly one (modulo 16), or there is no previous frame."""
    return previous is None or current == (previous + 1) % COUNTER_MODULO
