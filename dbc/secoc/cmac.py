"""The authenticator: AES-128-CMAC (RFC 4493, NIST SP 800-38B) with the ``cryptography`` package.

The MAC input of a frame (AUTOSAR SecOC's "data to authenticator") is::

    data ID (frame id, 2 bytes big-endian) || authentic payload || freshness value

where the authentic payload is the frame's data bytes with the MAC field(s) zeroed and the
freshness value is (epoch 4 bytes, tick 4 bytes, seq 1 byte), big-endian, in full (the frame
carries only its truncated part). The truncated MAC is the first ``bits`` bits of the 128-bit
CMAC, as an unsigned integer (SecOC truncates to the most significant bits).
"""

from __future__ import annotations

import struct

from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

KEY_BYTES = 16
MAC_BITS_FULL = 128
_FV = struct.Struct(">IIB")
_ID = struct.Struct(">H")


class Authenticator:
    """AES-CMAC under one key; keyed once, copied per frame (the key schedule is not redone)."""

    __slots__ = ("_proto",)

    def __init__(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"AES-128 key must be {KEY_BYTES} bytes, not {len(key)}")
        self._proto = CMAC(algorithms.AES(bytes(key)))

    def mac(self, data: bytes) -> bytes:
        """The full 16-byte CMAC of ``data``."""
        c = self._proto.copy()
        c.update(data)
        return c.finalize()

    def truncated(self, data: bytes, bits: int) -> int:
        """The first ``bits`` bits of the CMAC of ``data``, as an unsigned int."""
        return int.from_bytes(self.mac(data), "big") >> (MAC_BITS_FULL - bits)


def mac_input(data_id: int, authentic: bytes, epoch: int, tick: int, seq: int) -> bytes:
    """The bytes the MAC covers (see the module docstring)."""
    return _ID.pack(data_id) + authentic + _FV.pack(epoch & 0xFFFFFFFF, tick & 0xFFFFFFFF, seq)
