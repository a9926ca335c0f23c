"""Fuzzing the served proxy over its socket (hypothesis): thousands of malformed, truncated,
mutated, wrong-version, multi-frame and oversized requests. Every one gets the reply the proxy
gives in process (an ``error`` reply for each of these) or, over the socket's limit, is
dropped with its connection; a valid query afterwards is answered correctly.

The server runs in a thread on 127.0.0.1 over a real proxy (a small history of the tiny
scene, a deterministic synthetic localiser); every wait is bounded.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import cbor2
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import tiny_proxy
from connav.transfer.messages import (
    KIND_VERSION,
    MAX_MESSAGE_BYTES,
    VERSION,
    VERSIONS,
    BidQuery,
    ErrorReply,
    LocalizeQuery,
    ObjectMapQuery,
    ObjectMapReply,
    decode,
    encode,
)
from connav.transfer.network import SOCKET_LIMIT_BYTES, ProxyServer
from connav.transfer.proxy import encode_image

fuzz = settings(
    max_examples=500,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
REPLY_WAIT_MS = 10_000


@pytest.fixture(scope="module")
def served(tiny) -> Iterator[dict[str, Any]]:  # type: ignore[no-untyped-def]
    proxy = tiny_proxy(tiny)  # a fixed answer: the same request always gets the same reply
    history, matcher = proxy.history, proxy.matcher
    code = matcher.target_code(history.rgb[3:4])[0]
    view = encode_image(history.rgb[1])
    valid = [
        encode(ObjectMapQuery(11, code=code)),
        encode(LocalizeQuery(12, view)),
        encode(BidQuery(13, code, view)),
        encode(ObjectMapQuery(14, code=code, form="peaks", k=4)),
        encode(ObjectMapQuery(15, code=code, form="text", view=view)),
        encode(ObjectMapQuery(16, code=code, form="dense")),
    ]
    assert len(valid) == N_VALID
    ctx = zmq.Context()
    with ProxyServer(proxy, "tcp://127.0.0.1:0") as server:
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        assert server.endpoint is not None
        sock.connect(server.endpoint)
        yield {"proxy": proxy, "server": server, "sock": sock, "valid": valid, "ctx": ctx}
        sock.close(linger=0)
    ctx.term()


def ask(served: dict[str, Any], frames: list[bytes]) -> bytes:
    sock = served["sock"]
    sock.send_multipart(frames)
    assert sock.poll(REPLY_WAIT_MS, zmq.POLLIN), "no reply within 10 s"
    reply = sock.recv_multipart()
    assert len(reply) == 1
    return bytes(reply[0])


def assert_error_reply(served: dict[str, Any], request: bytes) -> ErrorReply:
    """Sent over the socket: the reply is an error reply, byte for byte the one the proxy
    gives in process."""
    reply = ask(served, [request])
    out = decode(reply)
    assert isinstance(out, ErrorReply), out
    assert out.error
    assert reply == served["proxy"].handle(request)
    return out


def assert_still_serving(served: dict[str, Any]) -> None:
    for q in served["valid"]:
        reply = ask(served, [q])
        assert not isinstance(decode(reply), ErrorReply)
        assert reply == served["proxy"].handle(q)


# Any CBOR value (what a sender may put anywhere).
cbor_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**64), 2**64)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=20,
)
FIELDS = ("v", "kind", "id", "code", "dim", "png", "map", "hyps", "novel", "error")
FIELDS += ("form", "k", "view", "peak", "mass_near", "cells", "place", "text")  # version 2
N_VALID = 6  # the valid queries of ``served``


def _fields(valid: bytes) -> dict[str, Any]:
    d = cbor2.loads(valid)
    assert isinstance(d, dict)
    return d


@settings(fuzz, max_examples=1500)
@given(data=st.binary(max_size=4096))
def test_random_bytes(served, data: bytes) -> None:  # type: ignore[no-untyped-def]
    assert_error_reply(served, data)


@settings(fuzz, max_examples=1000)
@given(which=st.integers(0, N_VALID - 1), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_queries(served, which: int, cut: float) -> None:  # type: ignore[no-untyped-def]
    valid = served["valid"][which]
    assert_error_reply(served, valid[: int(cut * len(valid))])


@fuzz
@given(which=st.integers(0, N_VALID - 1), version=cbor_values)
def test_wrong_versions(served, which: int, version: Any) -> None:  # type: ignore[no-untyped-def]
    d = _fields(served["valid"][which])
    # A kind is read from its first version on (a version-2 field makes a query version 2).
    first = 2 if "form" in d else KIND_VERSION[d["kind"]]
    if type(version) is int and version in VERSIONS and version >= first:
        return
    d["v"] = version
    out = assert_error_reply(served, cbor2.dumps(d))
    assert "version" in out.error


@fuzz
@given(
    which=st.integers(0, N_VALID - 1),
    key=st.sampled_from(FIELDS) | st.text(max_size=6),
    value=cbor_values,
    delete=st.booleans(),
)
def test_mutated_fields(served, which: int, key: str, value: Any, delete: bool) -> None:  # type: ignore[no-untyped-def]
    d = _fields(served["valid"][which])
    if delete:
        d.pop(key, None)
    else:
        d[key] = value
    request = cbor2.dumps(d)
    reply = ask(served, [request])
    # A mutation may leave a valid query (a new id, an extra key): then the proxy's own answer.
    assert reply == served["proxy"].handle(request)
    try:
        decode(request)
    except Exception:
        assert isinstance(decode(reply), ErrorReply)


@fuzz
@given(value=cbor_values)
def test_any_cbor_value(served, value: Any) -> None:  # type: ignore[no-untyped-def]
    assert_error_reply(served, cbor2.dumps(value))


@settings(max_examples=200, deadline=None, database=None)
@given(frames=st.lists(st.binary(max_size=256), min_size=2, max_size=4))
def test_multi_frame_requests(served, frames: list[bytes]) -> None:  # type: ignore[no-untyped-def]
    out = decode(ask(served, frames))
    assert isinstance(out, ErrorReply) and "one ZeroMQ frame" in out.error


def test_oversized_requests_get_an_error_reply_or_are_dropped(served) -> None:  # type: ignore[no-untyped-def]
    head = cbor2.dumps({"v": VERSION, "kind": "localize_query", "id": 77})
    # Over the message limit, within the socket's: an error reply naming the size.
    for n in (MAX_MESSAGE_BYTES + 1, SOCKET_LIMIT_BYTES):
        out = decode(ask(served, [head + b"\0" * (n - len(head))]))
        assert isinstance(out, ErrorReply) and f"{n} bytes exceeds" in out.error
        assert out.request_id == 77
    # Over the socket's limit: libzmq drops it with the connection, unread; nothing comes back
    # and the server goes on (the DEALER reconnects by itself).
    before = served["server"].stats.requests
    for n in (SOCKET_LIMIT_BYTES + 1, 3 * SOCKET_LIMIT_BYTES):
        served["sock"].send(b"\0" * n)
        assert not served["sock"].poll(1000, zmq.POLLIN)
    assert served["server"].stats.requests == before
    assert_still_serving(served)


def test_a_valid_query_is_answered_correctly_after_the_fuzz(served) -> None:  # type: ignore[no-untyped-def]
    assert_still_serving(served)
    reply = decode(ask(served, [served["valid"][0]]))
    assert isinstance(reply, ObjectMapReply) and reply.request_id == 11
    stats = served["server"].stats
    assert stats.internal == 0 and stats.late == 0  # no request ever crashed the proxy
