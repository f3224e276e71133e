"""`service.content_coding`: request bodies in gzip / deflate, decoded within a bound."""

from __future__ import annotations

import gzip
import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.content_coding import (
    BodyDecoder,
    DecodedTooLarge,
    InvalidCoding,
    UnsupportedCoding,
    parse_codings,
)


def _decode(codings: list[str], body: bytes, limit: int, chunk: int | None = None) -> bytes:
    decoder = BodyDecoder(codings, limit)
    step = chunk or max(len(body), 1)
    out = b"".join(decoder.feed(body[i : i + step]) for i in range(0, len(body), step))
    decoder.finish()
    return out


def test_parse_codings() -> None:
    assert parse_codings([b"gzip"]) == ["gzip"]
    assert parse_codings([b" GZIP , identity", b"deflate"]) == ["gzip", "deflate"]
    assert parse_codings([b"identity", b""]) == []
    with pytest.raises(UnsupportedCoding) as refused:
        parse_codings([b"gzip, br"])
    assert refused.value.coding == "br" and "'br'" in str(refused.value)


def test_each_coding_and_a_chain_decode() -> None:
    assert _decode(["gzip"], gzip.compress(b"hello"), 5) == b"hello"
    assert _decode(["x-gzip"], gzip.compress(b"hello"), 5) == b"hello"
    assert _decode(["deflate"], zlib.compress(b"hello"), 5) == b"hello"
    # Applied gzip then deflate (the header lists them so), undone deflate then gzip.
    chained = zlib.compress(gzip.compress(b"hello"))
    assert _decode(["gzip", "deflate"], chained, 100) == b"hello"
    assert _decode(["gzip"], b"", 5) == b""  # no body: nothing to decode


def test_the_limit_is_exact_at_every_stage() -> None:
    assert _decode(["gzip"], gzip.compress(b"x" * 10), 10) == b"x" * 10
    with pytest.raises(DecodedTooLarge, match="limit of 9 bytes"):
        _decode(["gzip"], gzip.compress(b"x" * 10), 9)
    # The outer stage's output (a 20-odd byte gzip stream) is bounded too.
    with pytest.raises(DecodedTooLarge):
        _decode(["gzip", "deflate"], zlib.compress(gzip.compress(b"x" * 10)), 12)


def test_a_bomb_stops_one_byte_past_the_limit() -> None:
    bomb = gzip.compress(b"\0" * 50_000_000)
    decoder = BodyDecoder(["gzip"], 1000)
    with pytest.raises(DecodedTooLarge):
        decoder.feed(bomb)
    assert decoder._produced == [1001]


@pytest.mark.parametrize(
    ("codings", "body", "fragment"),
    [
        (["gzip"], b"plain text", "not valid gzip"),
        (["deflate"], gzip.compress(b"x"), "not valid deflate"),
        (["gzip"], gzip.compress(b"x") + b"more", "after the end of the gzip"),
        (["gzip"], gzip.compress(b"x") * 2, "after the end of the gzip"),
        (["gzip"], gzip.compress(b"hello world")[:-3], "truncated"),
    ],
    ids=["not-gzip", "gzip-as-deflate", "trailing", "two-members", "truncated"],
)
def test_broken_bodies_name_the_problem(codings: list[str], body: bytes, fragment: str) -> None:
    with pytest.raises(InvalidCoding, match=fragment):
        _decode(codings, body, 1000)


@given(
    data=st.binary(max_size=2000),
    limit=st.integers(min_value=0, max_value=3000),
    chunk=st.integers(min_value=1, max_value=500),
    coding=st.sampled_from(["gzip", "deflate"]),
)
def test_chunked_decoding_is_the_body_or_too_large(
    data: bytes, limit: int, chunk: int, coding: str
) -> None:
    body = gzip.compress(data) if coding == "gzip" else zlib.compress(data)
    if len(data) <= limit:
        assert _decode([coding], body, limit, chunk) == data
    else:
        with pytest.raises(DecodedTooLarge):
            _decode([coding], body, limit, chunk)
