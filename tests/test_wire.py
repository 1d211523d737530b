"""Wire contract: every message round-trips; every malformed payload is rejected with WireError."""
from __future__ import annotations

import dataclasses
import tracemalloc
import zlib

import msgpack
import numpy as np
import pytest

from common import wire
from tests import wire_samples


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("msg", wire_samples.all_messages(), ids=lambda m: m.TYPE)
def test_every_message_round_trips(msg):
    back = wire.decode(type(msg), wire.encode(msg))
    for f in dataclasses.fields(msg):
        assert _equal(getattr(msg, f.name), getattr(back, f.name)), f.name


def _body(msg) -> dict:
    return msgpack.unpackb(wire.encode(msg), raw=False)


def _pack(body) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def _rejects(raw: bytes, msg_type=wire.TrajChunk, match: str | None = None):
    with pytest.raises(wire.WireError, match=match):
        wire.decode(msg_type, raw)


def test_truncated_bytes_rejected():
    raw = wire.encode(wire_samples.traj_chunk())
    for cut in (1, 10, len(raw) // 2, len(raw) - 1):
        _rejects(raw[:cut])


def test_garbage_and_non_map_rejected():
    _rejects(b"\xc1\xff\x00garbage")
    _rejects(_pack([1, 2, 3]), match="not a map")
    _rejects(b"")


def test_wrong_type_and_version_rejected():
    body = _body(wire_samples.segment())
    _rejects(_pack(body), wire.TrajChunk, match="expected traj_chunk")
    body["_v"] = 99
    _rejects(_pack(body), wire.Segment, match="schema version")


def test_unknown_and_missing_fields_rejected():
    body = _body(wire_samples.segment())
    body["sneaky"] = 1
    _rejects(_pack(body), wire.Segment, match="unknown fields")
    body = _body(wire_samples.segment())
    del body["true_return"]
    _rejects(_pack(body), wire.Segment, match="missing fields")


def test_wrong_scalar_types_rejected():
    for name, bad in (("policy_version", "3"), ("policy_version", 1.5), ("next_first", 1),
                      ("action_heads", "action"), ("episode_returns", ["x"]), ("actor_id", 7)):
        body = _body(wire_samples.traj_chunk())
        body[name] = bad
        _rejects(_pack(body), match=name)


def test_bad_ids_and_choices_rejected():
    body = _body(wire_samples.traj_chunk())
    body["actor_id"] = "../../etc"
    _rejects(_pack(body), match="bad id")
    label = _body(wire.LabelSubmit(label_id="l", pair_id="p", lease_id="q", choice="left", labeller="u"))
    label["choice"] = "both"
    _rejects(_pack(label), wire.LabelSubmit, match="not one of")


def _replace_array(body, name, array):
    body[name] = {"__nd__": [array.dtype.str, list(array.shape), array.tobytes()]}
    return _pack(body)


def test_wrong_dtype_rejected():
    body = _body(wire_samples.traj_chunk())
    _rejects(_replace_array(body, "obs_thwc", np.zeros((8, 16, 16, 3), np.float32)), match="dtype")


def test_wrong_shape_rejected():
    body = _body(wire_samples.traj_chunk())
    _rejects(_replace_array(body, "obs_thwc", np.zeros((8, 16, 16), np.uint8)), match="dims")
    body = _body(wire_samples.traj_chunk())  # T disagrees between fields
    _rejects(_replace_array(body, "first_t", np.zeros(7, bool)), match="disagrees")


def test_size_caps_rejected():
    body = _body(wire_samples.traj_chunk())
    big = np.zeros((wire.MAX_STEPS + 1,), np.float32)
    _rejects(_replace_array(body, "behaviour_logp_t", big), match="exceeds cap")
    body = _body(wire_samples.traj_chunk())
    body["behaviour_value_t"]["__nd__"][1] = [4000]   # header lies about the data size
    _rejects(_pack(body), match="do not fit")
    body = _body(wire_samples.traj_chunk())
    body["obs_thwc"]["__ndz__"][1] = [8, 16, 16, 4000]   # ... of a compressed array
    _rejects(_pack(body), match="not exactly")


def test_nan_and_inf_rejected():
    for bad in (np.nan, np.inf):
        body = _body(wire_samples.traj_chunk())
        logp = np.zeros(8, np.float32)
        logp[3] = bad
        _rejects(_replace_array(body, "behaviour_logp_t", logp), match="NaN")
    body = _body(wire_samples.preference())
    body["mu"] = float("nan")
    _rejects(_pack(body), wire.Preference, match="mu")


def test_object_dtype_rejected():
    body = _body(wire_samples.traj_chunk())
    body["obs_thwc"]["__ndz__"][0] = "|O"
    _rejects(_pack(body), match="dtype")


def test_sender_cannot_encode_invalid():
    msg = wire_samples.traj_chunk()
    msg.behaviour_logp_t = msg.behaviour_logp_t.astype(np.float64)
    with pytest.raises(wire.WireError):
        wire.encode(msg)


def test_keys_live_under_run_and_reject_bad_names():
    keys = wire.Keys("demo")
    assert keys.traj("actor-1") == "hppg/demo/traj/actor-1"
    assert keys.short(keys.prefs_since(7)) == "prefs/since/7"
    assert wire.Keys.seq_from_prefs_since(keys.prefs_since(7)) == 7
    with pytest.raises(ValueError):
        wire.Keys("a/b")
    with pytest.raises(wire.WireError):
        keys.traj("a*")


@pytest.mark.parametrize("dtype_str, shape, data", [
    ("V0", [8, 16, 16, 3], b""),                    # void of size 0: numpy's frombuffer raises ValueError
    ("(2,)<i4", [4], b"\0" * 32),                  # a subarray dtype
    ("|u1", [1] * 65, b"\0"),                      # more dims than numpy allows (ValueError)
    ("|u1", [1 << 63], b""),                       # a shape int past int64 (OverflowError)
    ("|u1", [1 << 62, 0], b""),                    # product 0 but a dim past the cap
    ("<U4", [2], b"\0" * 16),                      # strings
    ("|b1" * 40, [1], b"\0"),                      # a long dtype string
    ("[('a','<i4')]", [1], b"\0" * 4),             # a record dtype spelled as a string
])
def test_odd_array_headers_raise_only_wire_error(dtype_str, shape, data):
    """Each of these raised ValueError/OverflowError past decode before (issue 15)."""
    for msg, field in ((wire_samples.traj_chunk(), "obs_thwc"), (wire_samples.traj_chunk(), "state_arrays")):
        body = _body(msg)
        header = {"__nd__": [dtype_str, shape, data]}
        body[field] = [header] if field == "state_arrays" else header
        with pytest.raises(wire.WireError) as caught:
            wire.decode(wire.TrajChunk, _pack(body))
        assert caught.value.cause in ("dtype", "shape")


def test_preference_segments_may_differ_in_length_not_in_frame_size():
    pref = wire_samples.preference(L=25)
    pref.obs_b_thwc = pref.obs_b_thwc[:17]
    back = wire.decode(wire.Preference, wire.encode(pref))
    assert back.obs_a_thwc.shape[0] == 25 and back.obs_b_thwc.shape[0] == 17
    pref.obs_b_thwc = np.zeros((17, 8, 8, 3), np.uint8)
    with pytest.raises(wire.WireError, match="disagrees"):
        wire.encode(pref)


def test_prefs_since_key_rejects_huge_and_odd_numbers():
    keys = wire.Keys("demo")
    for tail in ("99999999999999999999999", str(1 << 62), "-1", "١٢", "7a"):
        with pytest.raises(wire.WireError) as caught:
            wire.Keys.seq_from_prefs_since(f"{keys.root}/prefs/since/{tail}")
        assert caught.value.cause == "seq"
    assert wire.Keys.seq_from_prefs_since(f"{keys.root}/prefs/since/{wire.MAX_SEQ}") == wire.MAX_SEQ


def test_rejections_carry_a_cause():
    causes = {}
    for name, raw in (("garbage", b"\xc1\xff"), ("list", _pack([1])), ("type", wire.encode(wire_samples.segment()))):
        with pytest.raises(wire.WireError) as caught:
            wire.decode(wire.TrajChunk, raw)
        causes[name] = caught.value.cause
    assert causes == {"garbage": "not_msgpack", "list": "not_map", "type": "wrong_type"}


def test_frames_travel_compressed_and_decode_exactly():
    chunk = wire_samples.traj_chunk()
    raw = wire.encode(chunk)
    body = _body(chunk)
    assert set(body["obs_thwc"]) == {"__ndz__"} and set(body["first_t"]) == {"__nd__"}
    np.testing.assert_array_equal(wire.decode(wire.TrajChunk, raw).obs_thwc, chunk.obs_thwc)
    smooth = np.zeros_like(chunk.obs_thwc)                           # game-like frames compress a lot
    chunk.obs_thwc = smooth
    assert len(zlib.compress(smooth.tobytes(), 1)) < smooth.nbytes // 20
    plain = _replace_array(_body(chunk), "obs_thwc", chunk.obs_thwc)   # an uncompressed array is accepted too
    np.testing.assert_array_equal(wire.decode(wire.TrajChunk, plain).obs_thwc, smooth)


def test_compressed_arrays_that_inflate_wrong_are_rejected_without_inflating_them():
    chunk = wire_samples.traj_chunk()
    want = chunk.obs_thwc.nbytes
    for data, why in ((b"not zlib at all", "bad zlib"),
                      (zlib.compress(bytes(want - 1)), "not exactly"),
                      (zlib.compress(bytes(64 << 20)), "not exactly"),        # a 64 MiB bomb in 64 KB
                      (zlib.compress(chunk.obs_thwc.tobytes()) + b"tail", "not exactly")):
        body = _body(chunk)
        body["obs_thwc"]["__ndz__"][2] = data
        payload = _pack(body)
        tracemalloc.start()
        with pytest.raises(wire.WireError, match=why) as err:
            wire.decode(wire.TrajChunk, payload)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert err.value.cause == "compressed" and peak < 4 * len(payload) + (1 << 20), peak   # never inflated
