"""Malformed payloads for the fuzz test: every one of them must be refused by ``wire.decode`` with WireError.

Kinds: random bytes, valid msgpack of the wrong shape, the right message type with one field broken (wrong
scalar type, NaN/inf, ints past 2**62, odd array headers such as dtype "V0", a subarray dtype, 65 dims, a
shape int of 2**63), truncated messages, and a few huge (50 MB) garbage payloads.
"""
from __future__ import annotations

import dataclasses
import zlib

import msgpack
import numpy as np

from common import wire

ODD_ARRAYS = [["V0", [4], b""], ["(2,)<i4", [2], b"\0" * 16], ["|u1", [1] * 65, b"\0"], ["|u1", [1 << 63], b""],
              ["<U4", [1], b"\0" * 4], ["|O", [1], b"\0" * 8], ["<f4", [3], b"\0" * 5], ["<f4", "x", b""],
              ["zz", [1], b"\0"], ["<c8", [1], b"\0" * 8], [1, [1], b""], ["|u1", [-1], b""]]
BAD_SCALARS = [float("nan"), float("inf"), -float("inf"), 1 << 63, -(1 << 63), "str", b"bytes", [1, 2], {"a": 1},
               None, True, 1.5, "x" * 5000]


def _body(msg: wire.Message) -> dict:
    return msgpack.unpackb(wire.encode(msg), raw=False)


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


class PayloadFactory:
    """``make(template)`` returns one malformed payload based on a valid ``template`` message."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def pick(self, seq):
        return seq[int(self.rng.integers(len(seq)))]

    def random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(0, 2000)))

    def wrong_shape(self) -> bytes:
        options = [lambda: [1, 2, 3], lambda: 7, lambda: "hello", lambda: {"x": 1}, lambda: {"_t": "nope", "_v": 1},
                   lambda: {1: 2}, lambda: [[{"__nd__": ["|u1", [1], b"\0"]}]], lambda: None]
        return _pack(self.pick(options)())

    def broken_field(self, template: wire.Message) -> bytes:
        body = _body(template)
        names = [f.name for f in dataclasses.fields(template)]
        choice = int(self.rng.integers(6))
        if choice == 0:
            body[self.pick(names)] = self.pick(BAD_SCALARS)
        elif choice == 1:
            arrays = [n for n in names if isinstance(body[n], dict) and {"__nd__", "__ndz__"} & set(body[n])]
            if arrays:
                name = self.pick(arrays)
                tag = next(iter(body[name]))         # a compressed field gets an odd compressed array
                odd = list(self.pick(ODD_ARRAYS))
                if tag == "__ndz__" and isinstance(odd[2], bytes) and self.rng.random() < 0.5:
                    odd[2] = zlib.compress(odd[2])
                body[name] = {tag: odd}
            else:
                body[self.pick(names)] = {"__nd__": list(self.pick(ODD_ARRAYS))}
        elif choice == 2:
            del body[self.pick(names)]
        elif choice == 3:
            body["_v"] = int(self.rng.integers(2, 100))
        elif choice == 4:
            body["unknown_field"] = 1
        else:
            body["_t"] = self.pick([t for t in wire.MESSAGE_TYPES if t != template.TYPE])
        return _pack(body)

    def truncated(self, template: wire.Message) -> bytes:
        raw = wire.encode(template)
        return raw[:int(self.rng.integers(0, len(raw)))]

    def make(self, template: wire.Message, expected, allow_huge: bool = False) -> bytes:
        """A payload that ``wire.decode(expected, ...)`` refuses with WireError (anything else it raises
        propagates: that is a bug the fuzz test reports)."""
        if allow_huge:
            return b"\xc6" + self.rng.bytes(50 * 2**20)   # "bin 32" header then 50 MB that do not fit it
        while True:
            kind = int(self.rng.integers(4))
            raw = (self.random_bytes() if kind == 0 else self.wrong_shape() if kind == 1
                   else self.broken_field(template) if kind == 2 else self.truncated(template))
            try:
                wire.decode(expected, raw)
            except wire.WireError:
                return raw
