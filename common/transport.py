"""Zenoh session helpers every service shell uses (no service calls zenoh directly).

Traps handled here (reference/zenoh-notes.md): multicast scouting off unless asked for; BLOCK congestion
control on every key where loss is not allowed (DROP is zenoh's default); a long BLOCK wait before a link
is closed; callbacks only decode and enqueue; sessions are always closed (a process that exits with a
callback subscriber declared hangs); never fork after a session is open (launch.py uses spawn).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import socket
import threading
import time
from collections import defaultdict
from typing import Callable

import zenoh

from common.config import TransportConfig
from common.stop_signals import stop_on_signals, supervisor_gone
from common.wire import (MAX_MESSAGE_BYTES, MAX_WEIGHTS_BYTES, WEIGHTS_PART_BYTES, Keys, Message, Stats,
                         WeightsAnnounce, WeightsBlob, WeightsPart, WeightsPartRequest, WireError, decode, encode)

log = logging.getLogger("hppg.transport")
INCARNATION_ENV = "HPPG_INCARNATION"   # set by launch.py all: the incarnation a child's stats must carry
MAX_REJECTED_KEYS = 64   # distinct keys with their own rejected/<key> counter (the Stats map holds 4096 entries)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(tc: TransportConfig, mode: str | None = None, listen: list[str] | None = None,
                 connect: list[str] | None = None) -> zenoh.Config:
    cfg = zenoh.Config.from_file(tc.zenoh_config) if tc.zenoh_config else zenoh.Config()   # TLS, ACL ...
    cfg.insert_json5("mode", json.dumps(mode or tc.mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(tc.multicast_scouting)))
    if not tc.multicast_scouting:
        cfg.insert_json5("scouting/gossip/enabled", "false")
    endpoints = tc.connect if connect is None else connect
    if endpoints:
        cfg.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    listen = tc.listen if listen is None else listen
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    # a receiver that stalls must not close links after zenoh's default 5 s
    cfg.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                     str(int(tc.block_timeout_s * 1e6)))
    if tc.user:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(tc.user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(tc.resolved_password()))
    return cfg


def open_session(tc: TransportConfig, **kw) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(tc, **kw))
    except zenoh.ZError as exc:
        where = ", ".join(kw.get("connect") or tc.connect) or "(no --connect given)"
        reason = str(exc).split("  at /")[0]   # zenoh appends the Rust source path of the error
        raise ConnectionError(f"cannot reach the Zenoh router at {where}: {reason}") from None


def open_router(tc: TransportConfig, listen: list[str], users_file: str = "") -> zenoh.Session:
    """A real Zenoh router inside this Python process (no zenohd needed)."""
    cfg = zenoh_config(tc, mode="router", listen=listen, connect=[])
    if users_file:
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(users_file))
    return zenoh.open(cfg)


def digest_of(blob: bytes) -> str:
    return hashlib.blake2b(blob, digest_size=16).hexdigest()


class Counters:
    """Thread-safe named counters (``rejected/traj/actor-0``, ``env_steps`` ...)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._values: dict[str, float] = defaultdict(float)

    def inc(self, name: str, amount: float = 1.0) -> None:
        with self._lock:
            self._values[name] += amount

    def set(self, name: str, value: float) -> None:
        with self._lock:
            self._values[name] = float(value)

    def get(self, name: str) -> float:
        with self._lock:
            return self._values.get(name, 0.0)

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return dict(self._values)


class Inbox:
    """Messages of one type from one key expression, decoded and validated off the zenoh thread.

    ``when_full="block"`` applies backpressure (with BLOCK publishers the sender waits);
    ``"drop_oldest"`` keeps the newest ``capacity`` messages and counts what it drops.
    """

    def __init__(self, node: "Node", key: str, msg_type, capacity: int, when_full: str,
                 max_bytes: int = MAX_MESSAGE_BYTES):
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self._node, self._type, self._when_full, self._max_bytes = node, msg_type, when_full, max_bytes
        self.key = key
        self._sub = node.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        short = self._node.keys.short(str(sample.key_expr))
        if len(sample.payload) > self._max_bytes:   # checked before any byte is copied or decoded
            self._node.reject(short, "too_big", f"{len(sample.payload)}-byte payload exceeds {self._max_bytes}")
            return
        msg = self._node.decode_or_count(self._type, sample.payload.to_bytes(), short)
        if msg is None:
            return
        if self._when_full == "block":
            while not self._node.stop.is_set():
                try:
                    self._queue.put((short, msg), timeout=0.5)
                    return
                except queue.Full:
                    continue
            return
        while True:
            try:
                self._queue.put_nowait((short, msg))
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self._node.counters.inc(f"dropped/{short}")
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None) -> tuple[str, Message] | None:
        """(short key, message) or None after ``timeout`` seconds."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, limit: int = 1 << 30) -> list[tuple[str, Message]]:
        out = []
        while len(out) < limit:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return out

    def qsize(self) -> int:
        return self._queue.qsize()

    def close(self) -> None:
        self._sub.undeclare()


class Publisher:
    """Encodes messages onto one key; ``reliable`` = BLOCK congestion control (never silently dropped)."""

    def __init__(self, node: "Node", key: str, reliable: bool):
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self._pub = node.session.declare_publisher(key, congestion_control=cc)
        self._node, self.key = node, key

    def put(self, msg: Message) -> int:
        payload = encode(msg)
        self._pub.put(payload)
        self._node.counters.inc(f"sent/{self._node.keys.short(self.key)}")
        return len(payload)

    def has_subscribers(self) -> bool:
        """Whether any subscriber on the bus matches this key now (zenoh's matching status)."""
        return bool(self._pub.matching_status.matching)

    def close(self) -> None:
        self._pub.undeclare()


class Node:
    """One service process on the bus: session, keys, counters, liveliness, stats, clean close.

    ``node.stop`` is set by the first SIGTERM/SIGINT (when ``handle_signals``) so service loops end cleanly;
    a second one exits at once (``common/stop_signals.py``).
    """

    def __init__(self, cfg, service: str, node_id: str, handle_signals: bool = True,
                 extra_stats: Callable[[], dict] | None = None):
        self.cfg, self.service, self.node_id = cfg, service, node_id
        self.keys = Keys(cfg.run.name)
        self.counters = Counters()
        # tells a restarted process's stats from its predecessor's; launch.py all hands each child its own
        self.incarnation = os.environ.pop(INCARNATION_ENV, "") or os.urandom(6).hex()
        self.stop = threading.Event()
        self._warned: set[tuple[str, str]] = set()
        self._rejected_keys: set[str] = set()
        self._closers: list[Callable[[], None]] = []
        self.extra_stats = extra_stats
        if handle_signals and threading.current_thread() is threading.main_thread():
            stop_on_signals(self.stop, f"{service}/{node_id}")
        self.session = open_session(cfg.transport)
        self._token = self.session.liveliness().declare_token(self.keys.alive(service, node_id))
        self._stats_pub = self.publisher(self.keys.stats(service, node_id), reliable=False)
        self._stats_thread = threading.Thread(target=self._stats_loop, daemon=True, name="stats")
        self._stats_thread.start()

    # ---- decoding with counting
    def decode_or_count(self, msg_type, raw: bytes, short_key: str):
        """The decoded message, or None after counting and logging the rejection (see :meth:`reject`)."""
        try:
            return decode(msg_type, raw)
        except WireError as exc:
            self.reject(short_key, exc.cause, str(exc))
            return None

    def reject(self, short_key: str, cause: str, detail: str) -> None:
        """Count one rejected message under ``rejected/<key>`` and ``rejected_cause/<key kind>/<cause>``; the
        first of each cause on each key kind is logged with its reason (later ones are counted only)."""
        kind = short_key.split("/")[0]
        if short_key not in self._rejected_keys:   # forged keys (traj/<any name>, prefs/since/<junk>) are
            if len(self._rejected_keys) >= MAX_REJECTED_KEYS:   # endless: past the cap, one counter per kind
                short_key = f"{kind}/_other"
            self._rejected_keys.add(short_key)
        self.counters.inc(f"rejected/{short_key}")
        self.counters.inc(f"rejected_cause/{kind}/{cause}")
        if (kind, cause) not in self._warned:
            self._warned.add((kind, cause))
            log.warning("%s/%s: rejected a message on %s (%s): %s", self.service, self.node_id, short_key, cause,
                        detail[:300])

    # ---- entities
    def publisher(self, key: str, reliable: bool = True) -> Publisher:
        pub = Publisher(self, key, reliable)
        self._closers.append(pub.close)
        return pub

    def subscribe(self, key: str, msg_type, capacity: int = 256, when_full: str = "block",
                  max_bytes: int = MAX_MESSAGE_BYTES) -> Inbox:
        inbox = Inbox(self, key, msg_type, capacity, when_full, max_bytes)
        self._closers.append(inbox.close)
        return inbox

    def serve(self, key: str, request_type, handler: Callable, complete: bool = True):
        """Queryable on ``key``: ``handler(request_msg_or_None, short_key)`` returns a Message or a list.

        ``request_type=None`` means the query carries no payload. A malformed request is counted and
        answered with an error reply; so is a handler exception (logged), the service keeps running.
        """
        def on_query(query):
            with query:
                short = self.keys.short(str(query.key_expr))
                request = None
                if request_type is not None:
                    raw = query.payload.to_bytes() if query.payload is not None else b""
                    request = self.decode_or_count(request_type, raw, short)
                    if request is None:
                        query.reply_err(b"malformed request")
                        return
                try:
                    replies = handler(request, short)
                except WireError as exc:  # the request (its key, say) breaks the contract
                    self.reject(short, exc.cause, str(exc))
                    query.reply_err(f"rejected: {exc}".encode())
                    return
                except Exception as exc:  # a bad request must never take the service down
                    self.counters.inc(f"errors/{short}")
                    log.exception("%s: handler for %s failed", self.service, short)
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                    return
                try:
                    payloads = [encode(r) for r in (replies if isinstance(replies, list) else [replies])]
                except WireError as exc:  # our own reply breaks the contract: an error, never a crash
                    self.counters.inc(f"errors/{short}")
                    log.error("%s: reply on %s not sent: %s", self.service, short, exc)
                    query.reply_err(f"reply not encodable: {exc}".encode())
                    return
                for payload in payloads:
                    query.reply(query.key_expr, payload)
        queryable = self.session.declare_queryable(key, on_query, complete=complete)
        self._closers.append(queryable.undeclare)
        return queryable

    def query(self, key: str, request: Message | None, reply_type, timeout: float = 5.0,
              every_queryable: bool = False) -> list[Message]:
        """All valid replies of one query (malformed ones counted under ``rejected/<key>``).

        Consolidation is off: zenoh's default keeps only the latest reply per key expression, and every
        reply of a paged queryable (``prefs/since/<n>``) carries the query's key. Zenoh asks only the nearest
        complete queryable unless ``every_queryable`` (weights: a forged queryable must not hide the real one).
        """
        payload = encode(request) if request is not None else None
        out = []
        short = self.keys.short(key)
        target = zenoh.QueryTarget.ALL if every_queryable else zenoh.QueryTarget.BEST_MATCHING
        for reply in self.session.get(key, payload=payload, timeout=timeout, target=target,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                msg = self.decode_or_count(reply_type, reply.ok.payload.to_bytes(), short)
                if msg is not None:
                    out.append(msg)
            else:
                self.counters.inc(f"error_replies/{short}")
                log.debug("error reply on %s: %s", short, reply.err.payload.to_bytes()[:200])
        return out

    # ---- stats
    def stats_message(self, final: bool = False) -> Stats:
        counters = self.counters.snapshot()
        counters["seconds/process_cpu"] = time.process_time()   # all threads: what this service costs the host
        if self.extra_stats is not None:
            counters.update({k: float(v) for k, v in self.extra_stats().items()})
        return Stats(service=self.service, node_id=self.node_id, counters=counters, final=final,
                     text={"incarnation": self.incarnation})

    def publish_stats(self, final: bool = False) -> None:
        try:
            self._stats_pub.put(self.stats_message(final))
        except Exception:  # stats are best-effort; never crash a service over them
            log.debug("stats publish failed", exc_info=True)

    def _stats_loop(self) -> None:
        while not self.stop.wait(self.cfg.transport.stats_every_s):
            if supervisor_gone():   # launch.py all was killed: do not run on unsupervised
                log.warning("%s/%s: the supervisor is gone; stopping", self.service, self.node_id)
                self.stop.set()
            self.publish_stats()

    def close(self) -> None:
        self.stop.set()
        self.publish_stats(final=True)
        time.sleep(0.05)
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception:
                pass
        self._token.undeclare()
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class WeightsPublisher:
    """Announces versioned weights on ``weights/<kind>`` and serves the newest blob on ``.../latest`` in pieces
    of ``WEIGHTS_PART_BYTES`` (``WeightsPartRequest`` → ``WeightsPart``), so weights of any size travel under
    the message cap. Only the newest blob is held (one copy besides the model)."""

    def __init__(self, node: Node, kind: str):
        self.node, self.kind = node, kind
        self._latest: tuple[int, str, bytes] | None = None     # (version, digest, blob)
        self._lock = threading.Lock()
        self._announce = node.publisher(node.keys.weights(kind), reliable=True)
        node.serve(node.keys.weights_latest(kind), WeightsPartRequest, self._on_part)

    def _on_part(self, request: WeightsPartRequest, _key):
        with self._lock:
            latest = self._latest
        if latest is None:
            return []                                          # no reply until the first version
        version, digest, blob = latest
        if request.version not in (0, version):
            raise WireError(f"version {request.version} is no longer served (newest: {version})")
        if not 0 <= request.offset <= max(len(blob) - 1, 0):
            raise WireError(f"offset {request.offset} outside the {len(blob)}-byte blob")
        data = bytes(memoryview(blob)[request.offset:request.offset + WEIGHTS_PART_BYTES])
        return WeightsPart(kind=self.kind, version=version, digest=digest, total_size=len(blob),
                           offset=request.offset, data=data)

    def publish(self, version: int, blob: bytes) -> None:
        digest = digest_of(blob)
        with self._lock:
            self._latest = (version, digest, blob)
        self._announce.put(WeightsAnnounce(kind=self.kind, version=version, digest=digest, size=len(blob)))
        self.node.counters.set(f"{self.kind}_version", version)


class WeightsFollower:
    """Keeps track of the newest announced version of ``kind`` and fetches blobs newer than we hold.

    A blob is fetched piece by piece into one preallocated buffer and its digest computed as the pieces
    arrive, so a receiver holds one copy of it (``unpack_state`` reads tensors out of that buffer without
    copying). If the publisher moves to a newer version mid-transfer, the fetch starts over on the newest.

    A version counts as held only once the caller's ``load`` has taken it: a blob that does not load (or fails
    the caller's checks: finite values, a sane normaliser, a network of the expected size) is refused, counted,
    and remembered by (version, digest), so a bad blob at a huge version never hides the real later ones.
    """

    MAX_REFUSED = 64   # (version, digest) pairs remembered as unusable

    def __init__(self, node: Node, kind: str, max_bytes: int = MAX_WEIGHTS_BYTES):
        self.node, self.kind, self.max_bytes = node, kind, max_bytes
        self.held_version = -1
        self._announced = -1
        self._refused: dict[tuple[int, str], None] = {}     # insertion-ordered, oldest forgotten first
        self._inbox = node.subscribe(node.keys.weights(kind), WeightsAnnounce, capacity=8, when_full="drop_oldest")

    def poll(self, force_query: bool = False, timeout: float = 5.0,
             load: Callable[[WeightsBlob], object] | None = None):
        """``load(blob)`` of a blob newer than the held one, or None. Late joiners call with ``force_query=True``.

        ``load`` returns what the caller keeps (default: the blob itself) or raises ``ValueError`` (e.g.
        ``WeightsBlobError``) for a blob it cannot use; the version is recorded as held only once it returned."""
        for _key, ann in self._inbox.drain():
            if (ann.version, ann.digest) not in self._refused:
                self._announced = max(self._announced, ann.version)
        if not force_query and self._announced <= self.held_version:
            return None
        for _attempt in range(3):            # a newer version replacing the one being fetched: start over
            first = self._part(0, 0, timeout)
            if first is None or first.version <= self.held_version:
                return None
            try:
                if first.total_size > self.max_bytes:
                    raise WireError(f"{first.total_size}-byte blob exceeds the {self.max_bytes}-byte limit")
                blob = self._fetch(first, timeout)
            except WireError as exc:          # counted; fetching the same version again would fail the same way
                self._refuse(first.version, first.digest, "pieces", f"{self.kind} weights v{first.version} "
                             f"ignored: {exc}")
                return None
            if blob is None:
                continue
            self.node.counters.inc(f"bytes_fetched/weights/{self.kind}", len(blob.blob))
            try:
                loaded = blob if load is None else load(blob)
            except ValueError as exc:
                self._refuse(blob.version, blob.digest, "weights_unusable",
                             f"ignoring {self.kind} weights v{blob.version}: {exc}")
                return None
            self.held_version = blob.version
            self._announced = max(self._announced, blob.version)
            return loaded
        return None

    def _refuse(self, version: int, digest: str, cause: str, detail: str) -> None:
        self._refused[(version, digest)] = None
        while len(self._refused) > self.MAX_REFUSED:
            self._refused.pop(next(iter(self._refused)))
        if self._announced == version:
            self._announced = self.held_version
        self.node.reject(self.node.keys.short(self.node.keys.weights_latest(self.kind)), cause, detail)

    def _part(self, version: int, offset: int, timeout: float) -> WeightsPart | None:
        replies = self.node.query(self.node.keys.weights_latest(self.kind),
                                  WeightsPartRequest(kind=self.kind, version=version, offset=offset),
                                  WeightsPart, timeout=timeout, every_queryable=True)
        usable = [p for p in replies if (p.version, p.digest) not in self._refused]
        return max(usable, key=lambda p: p.version, default=None)

    def _fetch(self, first: WeightsPart, timeout: float) -> WeightsBlob | None:
        """The rest of ``first``'s blob; None if its version went away; WireError if a piece does not fit."""
        buffer = bytearray(first.total_size)
        hasher = hashlib.blake2b(digest_size=16)
        part, offset = first, 0
        while True:
            if part.offset != offset or part.version != first.version or part.total_size != first.total_size \
                    or part.digest != first.digest or offset + len(part.data) > first.total_size \
                    or (not part.data and offset < first.total_size):
                raise WireError(f"piece at {part.offset} ({len(part.data)} bytes, v{part.version}) does not continue "
                                f"the {first.total_size}-byte blob at {offset}")
            buffer[offset:offset + len(part.data)] = part.data
            hasher.update(part.data)
            offset += len(part.data)
            if offset >= first.total_size:
                break
            part = self._part(first.version, offset, timeout)
            if part is None:
                return None                   # the publisher moved on (or is gone): the caller starts over
        if hasher.hexdigest() != first.digest:
            raise WireError(f"digest {hasher.hexdigest()} does not match the announced {first.digest}")
        return WeightsBlob(kind=self.kind, version=first.version, digest=first.digest, blob=buffer)


def wait_for(predicate: Callable[[], bool], timeout: float, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def alive_nodes(session: zenoh.Session, keys: Keys, timeout: float = 1.0) -> list[str]:
    """Short keys ``alive/<service>/<id>`` of every node present now."""
    return sorted({keys.short(str(r.ok.key_expr)) for r in session.liveliness().get(keys.alive_all(), timeout=timeout)
                  if r.ok is not None})


def runs_on_router(session: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """Names of the runs with at least one node present now (for messages about a wrong --run-name)."""
    return sorted({Keys.run_of(str(r.ok.key_expr)) for r in session.liveliness().get(Keys.alive_every_run(),
                                                                                     timeout=timeout)
                   if r.ok is not None})


def describe_runs(session: zenoh.Session, run: str) -> str:
    """``runs on this router: a, b`` (or that there are none), to follow a "nobody on run X" message."""
    others = [name for name in runs_on_router(session) if name != run]
    return f"runs on this router: {', '.join(others)}" if others else "no other run is on this router"
