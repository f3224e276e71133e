"""Request bodies sent with ``Content-Encoding: gzip`` or ``deflate``, decoded within a size bound.

Pure logic, no I/O: :func:`parse_codings` reads the header's codings and :class:`BodyDecoder`
undoes them chunk by chunk as the body arrives. The decoded body is bounded like a plain one
(``CHORUS_MAX_BODY_BYTES``): zlib is asked for at most one byte more than the room left, so a
decompression bomb costs at most the limit in memory before :class:`DecodedTooLarge` ends it.

``deflate`` is the zlib format (RFC 9110 §8.4.1.2), ``gzip`` and ``x-gzip`` one gzip member;
``identity`` is no coding. Codings are listed in the order the sender applied them and undone in
reverse (RFC 9110 §8.4).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Sequence

WINDOW_BITS = {
    "gzip": 16 + zlib.MAX_WBITS,
    "x-gzip": 16 + zlib.MAX_WBITS,
    "deflate": zlib.MAX_WBITS,
}
"""The codings decoded, and the zlib ``wbits`` that reads each (16 + … = the gzip wrapper)."""
SUPPORTED = ", ".join(name for name in WINDOW_BITS if not name.startswith("x-"))
"""What a 415 offers in ``Accept-Encoding``."""


class UnsupportedCoding(ValueError):
    """A content coding the server does not decode."""

    def __init__(self, coding: str) -> None:
        super().__init__(
            f"Content-Encoding {coding!r} is not supported; send the body as is or as {SUPPORTED}"
        )
        self.coding = coding


class InvalidCoding(ValueError):
    """A body that is not valid data of its declared coding (corrupt, truncated, trailing bytes)."""


class DecodedTooLarge(ValueError):
    """The decoded body would exceed the limit."""


def parse_codings(values: Iterable[bytes]) -> list[str]:
    """The codings of ``Content-Encoding`` header values, ``identity`` left out.

    Raises:
        UnsupportedCoding: A coding that is not in :data:`WINDOW_BITS`.
    """
    codings = []
    for value in values:
        for token in value.decode("latin-1").split(","):
            coding = token.strip().lower()
            if coding in ("", "identity"):
                continue
            if coding not in WINDOW_BITS:
                raise UnsupportedCoding(token.strip())
            codings.append(coding)
    return codings


class BodyDecoder:
    """Undo ``codings`` on a body fed in chunks; at most ``limit_bytes`` decoded at any stage."""

    def __init__(self, codings: Sequence[str], limit_bytes: int) -> None:
        self._codings = list(reversed(codings))
        self._stages = [zlib.decompressobj(WINDOW_BITS[c]) for c in self._codings]
        self._produced = [0] * len(self._stages)
        self._limit = limit_bytes
        self._fed = False

    def feed(self, data: bytes) -> bytes:
        """The decoded bytes of the next chunk ``data`` of the encoded body.

        Raises:
            InvalidCoding: The bytes so far are not valid data of the coding.
            DecodedTooLarge: The decoded body exceeds the limit.
        """
        self._fed = self._fed or bool(data)
        for index, (coding, stage) in enumerate(zip(self._codings, self._stages, strict=True)):
            if not data:
                return b""
            if stage.eof:
                raise InvalidCoding(f"bytes after the end of the {coding} data")
            room = self._limit - self._produced[index]
            try:
                # At most room + 1 bytes: one more than fits is enough to know it does not.
                data = stage.decompress(data, room + 1)
            except zlib.error as exc:
                raise InvalidCoding(f"body is not valid {coding} data ({exc})") from None
            self._produced[index] += len(data)
            if self._produced[index] > self._limit:
                raise DecodedTooLarge(
                    f"decoded ({coding}) request body exceeds the limit of {self._limit} bytes"
                )
            if stage.unused_data:
                raise InvalidCoding(f"bytes after the end of the {coding} data")
        return data

    def finish(self) -> None:
        """Check that the body ended where its coding does.

        Raises:
            InvalidCoding: A truncated stream (an empty body is an empty body).
        """
        if not self._fed:
            return
        for coding, stage in zip(self._codings, self._stages, strict=True):
            if not stage.eof:
                raise InvalidCoding(f"body ends inside its {coding} data (truncated)")
