"""The wire contract: every Zenoh key expression and every message HPPG sends (DESIGN §3).

Nothing outside this module spells a key or packs a payload by hand. A message is a dataclass
subclass of :class:`Message` with a type name and a schema version; :func:`encode` packs it with
msgpack (numpy arrays as raw or zlib-compressed bytes + dtype + shape, never pickle) and :func:`decode` unpacks and
validates it: field presence and types, array dtypes, shapes (symbolic dims must agree across
fields), size caps, finite floats. Anything wrong raises :class:`WireError`; services count and drop.
"""
from __future__ import annotations

import dataclasses
import math
import re
import typing
import zlib
from dataclasses import dataclass, field
from typing import ClassVar

import msgpack
import numpy as np

MAX_MESSAGE_BYTES = 1 << 30          # hard cap on any payload (weights blobs are the biggest)
MAX_WEIGHTS_BYTES = 4 << 30          # cap on a whole weights blob, fetched in pieces (3x VPT fp32: 2.1 GB)
MAX_FRAME_SIDE = 1024                # H, W of any frame array
MAX_STEPS = 4096                     # T / L of any chunk or segment
MAX_STR = 4096                       # any plain string field
MAX_DIMS = 8                         # ndim of any array (numpy's own limit, 64, raises ValueError)
MAX_SEQ = (1 << 62) - 1              # sequence numbers, versions, counters: every int field stays below 2**62
WEIGHTS_PART_BYTES = 8 << 20          # weights travel in pieces of this size (a 3x VPT state dict is ~2.1 GB)
PREFS_PAGE = 32                      # preferences per reply batch of prefs/since/<n> (~20 MB at 25×64×64)
_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
_DIM_CAPS = {"T": MAX_STEPS, "L": MAX_STEPS, "LB": MAX_STEPS, "H": MAX_FRAME_SIDE, "W": MAX_FRAME_SIDE,
             "VH": MAX_FRAME_SIDE, "VW": MAX_FRAME_SIDE, "C": 8, "A": 16}


class WireError(ValueError):
    """A payload that does not satisfy the contract; ``cause`` names the kind of fault for counters
    (``not_msgpack``, ``wrong_type``, ``fields``, ``dtype``, ``shape``, ``nonfinite``, ``seq`` ...)."""

    def __init__(self, message: str, cause: str = "invalid"):
        super().__init__(message)
        self.cause = cause


# ---------------------------------------------------------------- keys

class Keys:
    """Every key expression of run ``run`` (all under ``hppg/<run>/``)."""

    def __init__(self, run: str):
        if not _ID_RE.match(run):
            raise ValueError(f"run name {run!r}: use letters, digits, '_', '-', '.'")
        self.root = f"hppg/{run}"

    def traj(self, actor: str) -> str: return f"{self.root}/traj/{check_id(actor)}"
    def traj_all(self) -> str: return f"{self.root}/traj/*"
    def segments(self, actor: str) -> str: return f"{self.root}/segments/{check_id(actor)}"
    def segments_all(self) -> str: return f"{self.root}/segments/*"
    def weights(self, kind: str) -> str: return f"{self.root}/weights/{_kind(kind)}"
    def weights_latest(self, kind: str) -> str: return f"{self.root}/weights/{_kind(kind)}/latest"
    # a labeller asks on keys of its own id, so a router's ACL can tie the id to the authenticated user
    def pairs_next(self, labeller: str) -> str: return f"{self.root}/pairs/next/{check_id(labeller)}"
    def pairs_next_all(self) -> str: return f"{self.root}/pairs/next/*"
    def labels(self, labeller: str) -> str: return f"{self.root}/labels/{check_id(labeller)}"
    def labels_all(self) -> str: return f"{self.root}/labels/*"
    def prefs(self) -> str: return f"{self.root}/prefs"
    def prefs_since(self, seq: int) -> str:
        """Queryable replying with the preferences of seq > ``seq``, oldest first, at most PREFS_PAGE."""
        return f"{self.root}/prefs/since/{int(seq)}"
    def prefs_since_all(self) -> str: return f"{self.root}/prefs/since/*"
    def alive(self, service: str, node: str) -> str: return f"{self.root}/alive/{check_id(service)}/{check_id(node)}"
    def alive_all(self) -> str: return f"{self.root}/alive/**"
    def alive_of(self, service: str) -> str: return f"{self.root}/alive/{check_id(service)}/*"
    def stats(self, service: str, node: str) -> str: return f"{self.root}/stats/{check_id(service)}/{check_id(node)}"
    def stats_all(self) -> str: return f"{self.root}/stats/**"
    def stats_of(self, service: str) -> str: return f"{self.root}/stats/{check_id(service)}/*"

    def short(self, key: str) -> str:
        """The key without the run prefix, for counters and logs (``traj/actor-0``)."""
        return key[len(self.root) + 1:] if key.startswith(self.root + "/") else key

    @staticmethod
    def alive_every_run() -> str:
        """Presence tokens of every run on the router (to name the runs there when one is not found)."""
        return "hppg/*/alive/**"

    @staticmethod
    def run_of(key: str) -> str:
        """The run name in a key ``hppg/<run>/...``."""
        return key.split("/")[1]

    @staticmethod
    def check_labeller(short_key: str, labeller: str) -> None:
        """A request on ``pairs/next/<id>`` or ``labels/<id>`` must name that same labeller (WireError)."""
        if short_key.rsplit("/", 1)[-1] != labeller:
            raise WireError(f"labeller {labeller[:40]!r} asked on {short_key[:80]!r}, another labeller's key",
                            cause="labeller")

    @staticmethod
    def seq_from_prefs_since(key: str) -> int:
        tail = key.rsplit("/", 1)[-1]
        if not (tail.isascii() and tail.isdigit()) or len(tail) > 19 or int(tail) > MAX_SEQ:
            raise WireError(f"prefs/since: expected a sequence number 0..{MAX_SEQ}, got {tail[:40]!r}", cause="seq")
        return int(tail)


WEIGHT_KINDS = ("policy", "reward")


def _kind(kind: str) -> str:
    if kind not in WEIGHT_KINDS:
        raise ValueError(f"weights kind must be one of {WEIGHT_KINDS}, got {kind!r}")
    return kind


def check_id(value: str) -> str:
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise WireError(f"bad id {value!r}: 1-128 of [A-Za-z0-9_.-]", cause="id")
    return value


# ---------------------------------------------------------------- field specs

def array(dtypes: str | tuple[str, ...], shape: tuple, finite: bool = True, empty_default: bool = False,
          compress: bool = False):
    """An ndarray field: allowed dtype(s), shape of ints (fixed), strs (symbolic, shared) or None (free).
    ``compress``: sent zlib-compressed (frames: lossless, ~12× smaller for Crafter at ~1 ms per 64×64×64 chunk)."""
    dtypes = (dtypes,) if isinstance(dtypes, str) else dtypes
    meta = {"array": (tuple(np.dtype(d) for d in dtypes), tuple(shape), finite), "compress": compress}
    if empty_default:
        return field(default_factory=lambda: np.zeros((0,) * len(shape), dtypes[0]), metadata=meta)
    return field(default=None, metadata=meta)


def ident():
    return field(default="", metadata={"id": True})


def choice(*options: str):
    return field(default=options[0], metadata={"choice": options})


@dataclass
class Message:
    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1


# ---------------------------------------------------------------- messages

@dataclass
class TrajChunk(Message):
    """``traj/<actor>``: T consecutive steps of one env, with the policy state at the chunk's start."""
    TYPE: ClassVar[str] = "traj_chunk"
    actor_id: str = ident()
    env_index: int = 0
    chunk_index: int = 0
    policy_version: int = 0
    action_heads: list[str] = field(default_factory=list)       # column order of actions_ta
    obs_thwc: np.ndarray = array("uint8", ("T", "H", "W", "C"), compress=True)
    actions_ta: np.ndarray = array("int64", ("T", "A"))
    behaviour_logp_t: np.ndarray = array("float32", ("T",))
    behaviour_value_t: np.ndarray = array("float32", ("T",))    # the acting policy's value head
    first_t: np.ndarray = array("bool", ("T",))                 # True where an episode starts at t
    env_reward_t: np.ndarray = array("float32", ("T",))         # true reward: metrics, oracle, reward=env only
    next_obs_hwc: np.ndarray = array("uint8", ("H", "W", "C"))  # obs after the last step (bootstrap)
    next_first: bool = False                                    # the step after the chunk starts an episode
    state_arrays: list[np.ndarray] = field(default_factory=list)  # policy_api.state_to_arrays, batch 1
    episode_returns: list[float] = field(default_factory=list)  # true returns of episodes that ended here
    episode_lengths: list[int] = field(default_factory=list)


@dataclass
class Segment(Message):
    """``segments/<actor>``: a clip of L steps offered for labelling."""
    TYPE: ClassVar[str] = "segment"
    VERSION: ClassVar[int] = 2       # 2: the viewing frames travel as a WebM clip (was raw view_thwc)
    segment_id: str = ident()
    actor_id: str = ident()
    policy_version: int = 0
    start_step: int = 0
    obs_thwc: np.ndarray = array("uint8", ("L", "H", "W", "C"), compress=True)   # model-input frames
    view_webm: bytes = b""           # frames rendered for people, VP8/WebM (common.video; ~130 KB, raw 4.9 MB)
    env_reward_t: np.ndarray = array("float32", ("L",))             # true rewards (oracle/metrics only)
    true_return: float = 0.0


@dataclass
class WeightsAnnounce(Message):
    """``weights/<kind>``: a new version exists; fetch it from ``weights/<kind>/latest``."""
    TYPE: ClassVar[str] = "weights_announce"
    kind: str = choice(*WEIGHT_KINDS)
    version: int = 0
    digest: str = ""
    size: int = 0


@dataclass
class WeightsPartRequest(Message):
    """Query payload of ``weights/<kind>/latest``: the piece at ``offset`` of ``version`` (0 = the newest)."""
    TYPE: ClassVar[str] = "weights_part_request"
    kind: str = choice(*WEIGHT_KINDS)
    version: int = 0
    offset: int = 0


@dataclass
class WeightsPart(Message):
    """Reply of ``weights/<kind>/latest``: ``data`` = bytes [offset, offset + len) of a ``total_size`` blob whose
    blake2b-128 is ``digest``; at most ``WEIGHTS_PART_BYTES`` each, so weights of any size fit the message cap."""
    TYPE: ClassVar[str] = "weights_part"
    kind: str = choice(*WEIGHT_KINDS)
    version: int = 0
    digest: str = ""
    total_size: int = 0
    offset: int = 0
    data: bytes = b""


@dataclass
class WeightsBlob(Message):
    """A whole weights blob as :class:`common.transport.WeightsFollower` returns it, reassembled from
    :class:`WeightsPart` pieces and checked against its digest: safetensors bytes (metadata inside)."""
    TYPE: ClassVar[str] = "weights_blob"
    kind: str = choice(*WEIGHT_KINDS)
    version: int = 0
    digest: str = ""
    blob: bytes = b""


@dataclass
class PairRequest(Message):
    """Query payload of ``pairs/next``."""
    TYPE: ClassVar[str] = "pair_request"
    labeller: str = ident()
    want_clips: bool = True      # synthetic teachers need no video


@dataclass
class PairOffer(Message):
    """Reply of ``pairs/next``: a leased pair, or status "none" when nothing is waiting."""
    TYPE: ClassVar[str] = "pair_offer"
    status: str = choice("ok", "none")
    pair_id: str = ""
    lease_id: str = ""
    lease_expires_s: float = 0.0          # seconds from now
    left_segment_id: str = ""
    right_segment_id: str = ""
    left_clip: bytes = b""
    right_clip: bytes = b""
    clip_mime: str = ""
    task_text: str = ""
    labelled: int = 0
    waiting: int = 0
    left_env_reward_t: np.ndarray = array("float32", (None,), empty_default=True)   # oracle only
    right_env_reward_t: np.ndarray = array("float32", (None,), empty_default=True)
    message: str = ""
    evaluation: bool = False              # a `launch.py compare` pair: judges agents, never trains a reward model


LABEL_CHOICES = ("left", "right", "equal", "incomparable")


@dataclass
class LabelSubmit(Message):
    """Query payload of ``labels``; idempotent by label_id."""
    TYPE: ClassVar[str] = "label_submit"
    label_id: str = ident()
    pair_id: str = ident()
    lease_id: str = ident()
    choice: str = choice(*LABEL_CHOICES)
    labeller: str = ident()
    time_taken_s: float = 0.0


@dataclass
class LabelAck(Message):
    """Reply of ``labels``, sent only after the label is committed."""
    TYPE: ClassVar[str] = "label_ack"
    label_id: str = ""
    status: str = choice("stored", "duplicate", "error")
    message: str = ""


@dataclass
class Preference(Message):
    """``prefs`` and replies of ``prefs/since/<n>``: one label with both clips' model frames."""
    TYPE: ClassVar[str] = "preference"
    seq: int = 0                     # contiguous from 1; gaps are filled by prefs/since/<n>
    label_id: str = ident()
    pair_id: str = ident()
    segment_a_id: str = ident()
    segment_b_id: str = ident()
    mu: float = 0.5                  # P(a ≻ b): 1 a preferred, 0 b preferred, 0.5 equal (eq. 3.11)
    labeller: str = ident()
    obs_a_thwc: np.ndarray = array("uint8", ("L", "H", "W", "C"), compress=True)
    obs_b_thwc: np.ndarray = array("uint8", ("LB", "H", "W", "C"), compress=True)   # lengths may differ, frames not
    true_return_a: float = 0.0       # oracle metrics only: the true return of the steps the clip shows
    true_return_b: float = 0.0


@dataclass
class PreferenceSkip(Message):
    """``prefs`` and replies of ``prefs/since/<n>``: sequence number ``seq`` holds no usable preference (its
    frames are gone, or the pair cannot be sent); the reward service moves past it instead of waiting."""
    TYPE: ClassVar[str] = "preference_skip"
    seq: int = 0
    label_id: str = ident()
    reason: str = ""


PREFERENCE_TYPES = (Preference, PreferenceSkip)   # what ``prefs`` and ``prefs/since/<n>`` carry


@dataclass
class Stats(Message):
    """``stats/<service>/<id>``: periodic counters; ``final`` on clean exit."""
    TYPE: ClassVar[str] = "stats"
    service: str = ident()
    node_id: str = ident()
    counters: dict[str, float] = field(default_factory=dict)
    text: dict[str, str] = field(default_factory=dict)
    final: bool = False


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (TrajChunk, Segment, WeightsAnnounce, WeightsPartRequest, WeightsPart, WeightsBlob,
                              PairRequest, PairOffer, LabelSubmit, LabelAck, Preference, PreferenceSkip, Stats)}


# ---------------------------------------------------------------- codec

ZLIB_LEVEL = 1                       # compressed array fields: fastest level (Crafter frames: ~12×)


def _pack_array(a: np.ndarray, compress: bool = False) -> dict:
    a = np.ascontiguousarray(a)
    if compress:
        return {"__ndz__": [a.dtype.str, list(a.shape), zlib.compress(a.tobytes(), ZLIB_LEVEL)]}
    return {"__nd__": [a.dtype.str, list(a.shape), a.tobytes()]}


def _inflate(path: str, data: bytes, size: int) -> bytes:
    """Exactly ``size`` bytes from zlib ``data``; never inflates more than ``size`` + 1 (no zip bombs)."""
    if size > MAX_MESSAGE_BYTES:
        raise WireError(f"{path}: {size} bytes exceed the cap", cause="too_big")
    inflater = zlib.decompressobj()
    try:
        out = inflater.decompress(data, size + 1)
    except zlib.error as exc:
        raise WireError(f"{path}: bad zlib data: {exc}", cause="compressed") from None
    if len(out) != size or not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
        raise WireError(f"{path}: compressed data is not exactly {size} bytes", cause="compressed")
    return out


def _unpack_array(path: str, value) -> np.ndarray:
    tag = next(iter(value), None) if isinstance(value, dict) and len(value) == 1 else None
    if tag not in ("__nd__", "__ndz__") or not isinstance(value[tag], list) or len(value[tag]) != 3:
        raise WireError(f"{path}: expected an array", cause="array")
    dtype_str, shape, data = value[tag]
    if not isinstance(dtype_str, str) or not isinstance(shape, list) or not isinstance(data, bytes):
        raise WireError(f"{path}: malformed array header", cause="array")
    if len(dtype_str) > 8 or len(shape) > MAX_DIMS or not all(
            isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_SEQ for d in shape):
        raise WireError(f"{path}: bad dtype or shape {dtype_str[:16]!r} {shape[:MAX_DIMS + 1]}", cause="shape")
    try:
        dtype = np.dtype(dtype_str)
    except Exception:   # numpy raises TypeError, ValueError, SyntaxError ... for odd strings
        raise WireError(f"{path}: unknown dtype {dtype_str!r}", cause="dtype") from None
    # plain numbers and bools only: no objects, records, subarrays ("(2,)<i4"), void ("V0"), strings
    if dtype.kind not in "biuf" or dtype.shape != () or dtype.names is not None or dtype.itemsize == 0:
        raise WireError(f"{path}: dtype {dtype_str!r} is not a plain numeric dtype", cause="dtype")
    if tag == "__ndz__":
        data = _inflate(path, data, math.prod(shape) * dtype.itemsize)
    if math.prod(shape) * dtype.itemsize != len(data):
        raise WireError(f"{path}: {len(data)} bytes do not fit shape {shape} of {dtype}", cause="shape")
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    except (ValueError, TypeError, OverflowError) as exc:
        raise WireError(f"{path}: {type(exc).__name__}: {exc}", cause="array") from None


def _encode_value(value):
    if isinstance(value, np.ndarray):
        return _pack_array(value)
    if isinstance(value, list):
        return [_encode_value(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(msg: Message) -> bytes:
    """Pack ``msg`` (validated first, so a sender cannot emit what receivers would reject)."""
    validate(msg)
    body = {"_t": msg.TYPE, "_v": msg.VERSION}
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        body[f.name] = _pack_array(value, True) if f.metadata.get("compress") else _encode_value(value)
    return msgpack.packb(body, use_bin_type=True)


def decode(expected: type[Message] | tuple[type[Message], ...], raw: bytes) -> Message:
    """Unpack and validate one payload of the expected type(s); raises WireError."""
    if len(raw) > MAX_MESSAGE_BYTES:
        raise WireError(f"payload of {len(raw)} bytes exceeds the {MAX_MESSAGE_BYTES} cap", cause="too_big")
    try:
        body = msgpack.unpackb(raw, raw=False, strict_map_key=True, use_list=True,
                               max_bin_len=MAX_MESSAGE_BYTES, max_str_len=1 << 20)
    except Exception as exc:  # msgpack raises several types for truncated/garbage input
        raise WireError(f"not a msgpack payload: {type(exc).__name__}: {exc}", cause="not_msgpack") from None
    if not isinstance(body, dict):
        raise WireError("payload is not a map", cause="not_map")
    types = expected if isinstance(expected, tuple) else (expected,)
    cls = MESSAGE_TYPES.get(body.get("_t")) if isinstance(body.get("_t"), str) else None
    if cls is None or cls not in types:
        raise WireError(f"expected {'/'.join(t.TYPE for t in types)}, got type {body.get('_t')!r}", cause="wrong_type")
    if body.get("_v") != cls.VERSION:
        raise WireError(f"{cls.TYPE}: schema version {body.get('_v')!r}, this build speaks {cls.VERSION}",
                        cause="version")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    extra = set(body) - set(fields) - {"_t", "_v"}
    if extra:
        raise WireError(f"{cls.TYPE}: unknown fields {sorted(extra)}", cause="fields")
    missing = set(fields) - set(body)
    if missing:
        raise WireError(f"{cls.TYPE}: missing fields {sorted(missing)}", cause="fields")
    hints = typing.get_type_hints(cls)
    try:
        values = {}
        for name, f in fields.items():
            values[name] = _decode_field(f"{cls.TYPE}.{name}", body[name], hints[name], f)
        msg = cls(**values)
        validate(msg)
    except WireError:
        raise
    except Exception as exc:   # a check above missed a case: still only WireError leaves decode
        raise WireError(f"{cls.TYPE}: {type(exc).__name__}: {exc}", cause="invalid") from None
    return msg


def _decode_field(path, value, hint, f):
    if "array" in f.metadata:
        return None if value is None else _unpack_array(path, value)
    if typing.get_origin(hint) is list and typing.get_args(hint)[0] is np.ndarray:
        if not isinstance(value, list) or len(value) > 256:
            raise WireError(f"{path}: expected a list of arrays", cause="array")
        return [_unpack_array(f"{path}[{i}]", v) for i, v in enumerate(value)]
    return value


# ---------------------------------------------------------------- validation

def _check_scalar(path: str, value, hint) -> None:
    origin = typing.get_origin(hint)
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool) and -MAX_SEQ <= value <= MAX_SEQ
    elif hint is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    elif hint is str:
        ok = isinstance(value, str) and len(value) <= MAX_STR
    elif hint is bytes:
        ok = isinstance(value, bytes) and len(value) <= MAX_MESSAGE_BYTES
    elif origin is list:
        (item,) = typing.get_args(hint)
        ok = isinstance(value, list) and len(value) <= 4096
        if ok:
            for i, v in enumerate(value):
                _check_scalar(f"{path}[{i}]", v, item)
    elif origin is dict:
        key_t, val_t = typing.get_args(hint)
        ok = isinstance(value, dict) and len(value) <= 4096
        if ok:
            for k, v in value.items():
                _check_scalar(f"{path} key", k, key_t)
                _check_scalar(f"{path}[{k!r}]", v, val_t)
    else:
        raise WireError(f"{path}: unsupported field type {hint}", cause="invalid")
    if not ok:
        raise WireError(f"{path}: expected {getattr(hint, '__name__', hint)}, got {type(value).__name__}",
                        cause="scalar")


def validate(msg: Message) -> None:
    """Types, ids, choices, array dtype/shape/finiteness with shared symbolic dims, size caps."""
    hints = typing.get_type_hints(type(msg))
    dims: dict[str, int] = {}
    for f in dataclasses.fields(msg):
        path, value, hint = f"{msg.TYPE}.{f.name}", getattr(msg, f.name), hints[f.name]
        if "array" in f.metadata:
            dtypes, shape, finite = f.metadata["array"]
            if value is None:
                raise WireError(f"{path}: missing array", cause="array")
            _check_array(path, value, dtypes, shape, finite, dims)
            continue
        if typing.get_origin(hint) is list and typing.get_args(hint)[0] is np.ndarray:
            if not isinstance(value, list) or len(value) > 256:
                raise WireError(f"{path}: expected a list of arrays", cause="array")
            for i, a in enumerate(value):
                _check_array(f"{path}[{i}]", a, None, None, True, dims)
            continue
        _check_scalar(path, value, hint)
        if f.metadata.get("id"):
            check_id(value)
        if "choice" in f.metadata and value not in f.metadata["choice"]:
            raise WireError(f"{path}: {value!r} not one of {f.metadata['choice']}", cause="choice")


def _check_array(path, a, dtypes, shape, finite, dims) -> None:
    if not isinstance(a, np.ndarray):
        raise WireError(f"{path}: expected ndarray, got {type(a).__name__}", cause="array")
    if dtypes is not None and a.dtype not in dtypes:
        raise WireError(f"{path}: dtype {a.dtype} not in {[str(d) for d in dtypes]}", cause="dtype")
    if a.dtype.kind not in "biuf" or a.dtype.shape != () or a.dtype.names is not None:
        raise WireError(f"{path}: dtype {a.dtype} is not a plain numeric dtype", cause="dtype")
    if a.ndim > MAX_DIMS:
        raise WireError(f"{path}: {a.ndim} dims exceed {MAX_DIMS}", cause="shape")
    if a.nbytes > MAX_MESSAGE_BYTES:
        raise WireError(f"{path}: {a.nbytes} bytes exceeds the cap", cause="too_big")
    if shape is not None:
        if a.ndim != len(shape):
            raise WireError(f"{path}: expected {len(shape)} dims {shape}, got shape {a.shape}", cause="shape")
        for want, got in zip(shape, a.shape):
            if isinstance(want, int) and want != got:
                raise WireError(f"{path}: shape {a.shape} does not match {shape}", cause="shape")
            if isinstance(want, str):
                if got > _DIM_CAPS.get(want, MAX_STEPS):
                    raise WireError(f"{path}: dim {want}={got} exceeds cap {_DIM_CAPS.get(want, MAX_STEPS)}",
                                    cause="shape")
                if dims.setdefault(want, got) != got:
                    raise WireError(f"{path}: dim {want}={got} disagrees with {dims[want]} elsewhere", cause="shape")
    if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
        raise WireError(f"{path}: contains NaN or Inf", cause="nonfinite")
