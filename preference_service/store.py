"""The preference service's durable store: one SQLite database in WAL mode (DESIGN §4).

Tables: ``segments`` (metadata; frames live in clip files, see :mod:`clips`), ``pairs``, ``leases``,
``labels`` (append-only, primary key = the client's label id, so a retried label is a no-op) and
``prefs`` (the sequence-numbered preferences published to the reward service; ``incomparable``
labels never get one). Every write is one transaction. A label's transaction is durable
(``synchronous=FULL``: fsync of the WAL before COMMIT returns), and the caller acks the label only after it, so an
acked label survives kill -9 and power loss. The other writes (segments, pairs, leases) commit with
``synchronous=NORMAL``: no fsync, so a lease costs no disk flush on the ``pairs/next`` path. They survive kill -9
(the WAL is written at COMMIT) and each durable commit fsyncs the WAL up to itself, so after a power loss the
database still holds every row an acked label refers to; what may be lost is only pairing work done since, which
is redone.

The store is not thread-safe by itself: :class:`preference_service.core.PreferenceCore` serialises
all calls under one lock.
"""
from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA = """
CREATE TABLE IF NOT EXISTS segments (
    segment_id     TEXT PRIMARY KEY,
    actor_id       TEXT NOT NULL,
    policy_version INTEGER NOT NULL,
    start_step     INTEGER NOT NULL,
    length         INTEGER NOT NULL,
    true_return    REAL NOT NULL,
    rewards        BLOB NOT NULL,          -- float32 true reward per step (oracle/metrics only)
    received_at    REAL NOT NULL,
    obs_file       TEXT NOT NULL,
    clip_file      TEXT NOT NULL,
    clip_mime      TEXT NOT NULL,
    bytes          INTEGER NOT NULL,       -- disk used by the segment's files
    times_paired   INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS segments_by_age ON segments(received_at);
CREATE TABLE IF NOT EXISTS pairs (
    pair_id      TEXT PRIMARY KEY,
    left_id      TEXT NOT NULL,
    right_id     TEXT NOT NULL,
    created_at   REAL NOT NULL,
    method       TEXT NOT NULL,            -- random | disagreement | import
    copies       INTEGER NOT NULL,         -- labels wanted from distinct labellers (2: agreement stats)
    labels_count INTEGER NOT NULL DEFAULT 0,
    closed       INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS pairs_open ON pairs(closed, created_at);
CREATE TABLE IF NOT EXISTS leases (
    lease_id   TEXT PRIMARY KEY,
    pair_id    TEXT NOT NULL,
    labeller   TEXT NOT NULL,
    issued_at  REAL NOT NULL,
    expires_at REAL NOT NULL,
    used       INTEGER NOT NULL DEFAULT 0  -- 1 once a label was stored under it
);
CREATE INDEX IF NOT EXISTS leases_by_pair ON leases(pair_id, used, expires_at);
CREATE INDEX IF NOT EXISTS leases_by_labeller ON leases(labeller, used, expires_at);
CREATE TABLE IF NOT EXISTS labels (
    label_id    TEXT PRIMARY KEY,
    pair_id     TEXT NOT NULL,
    lease_id    TEXT NOT NULL,
    labeller    TEXT NOT NULL,
    choice      TEXT NOT NULL,
    mu          REAL,                      -- P(left ≻ right); NULL for incomparable
    time_taken  REAL NOT NULL,
    stored_at   REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS labels_by_pair ON labels(pair_id);
CREATE INDEX IF NOT EXISTS labels_by_labeller ON labels(labeller);
CREATE TABLE IF NOT EXISTS prefs (
    seq      INTEGER PRIMARY KEY AUTOINCREMENT,
    label_id TEXT NOT NULL UNIQUE,
    pair_id  TEXT NOT NULL,
    left_id  TEXT NOT NULL,
    right_id TEXT NOT NULL,
    mu       REAL NOT NULL
);
"""


@dataclass
class SegmentRow:
    segment_id: str
    actor_id: str
    policy_version: int
    start_step: int
    length: int
    true_return: float
    rewards_t: np.ndarray
    received_at: float
    obs_file: str
    clip_file: str
    clip_mime: str
    bytes: int
    times_paired: int = 0


@dataclass
class PairRow:
    pair_id: str
    left_id: str
    right_id: str
    created_at: float
    method: str
    copies: int
    labels_count: int
    closed: int


@dataclass
class LeaseRow:
    lease_id: str
    pair_id: str
    labeller: str
    issued_at: float
    expires_at: float
    used: int


@dataclass
class LabelRow:
    label_id: str
    pair_id: str
    lease_id: str
    labeller: str
    choice: str
    mu: float | None
    time_taken: float
    stored_at: float


@dataclass
class PrefRow:
    seq: int
    label_id: str
    pair_id: str
    left_id: str
    right_id: str
    mu: float


class Store:
    """SQLite (WAL) tables of the preference service; see the module docstring."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # autocommit mode: every transaction is an explicit BEGIN IMMEDIATE ... COMMIT below
        self.db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False, timeout=30.0)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")   # per transaction, see transaction(durable=...)
        self._synchronous = "FULL"
        self.db.execute("PRAGMA foreign_keys=OFF")
        self.db.executescript(SCHEMA)

    def close(self) -> None:
        self.db.close()

    # ------------------------------------------------------------ transactions

    def transaction(self, durable: bool = False):
        """``with store.transaction():`` — BEGIN IMMEDIATE, COMMIT on success, ROLLBACK on error. ``durable``:
        COMMIT returns only once the WAL is on disk (labels: acked after it); else no fsync (module docstring)."""
        wanted = "FULL" if durable else "NORMAL"
        if wanted != self._synchronous:   # a PRAGMA outside any transaction: it applies to the next COMMIT
            self.db.execute(f"PRAGMA synchronous={wanted}")
            self._synchronous = wanted
        return _Txn(self.db)

    # ------------------------------------------------------------ segments

    def insert_segment(self, s: SegmentRow) -> None:
        self.db.execute(
            "INSERT INTO segments VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (s.segment_id, s.actor_id, s.policy_version, s.start_step, s.length, s.true_return,
             np.asarray(s.rewards_t, np.float32).tobytes(), s.received_at, s.obs_file, s.clip_file,
             s.clip_mime, s.bytes, s.times_paired))

    def segment(self, segment_id: str) -> SegmentRow | None:
        row = self.db.execute("SELECT * FROM segments WHERE segment_id=?", (segment_id,)).fetchone()
        return _segment_row(row) if row else None

    def segment_totals(self) -> tuple[int, int]:
        """(number of segments, bytes on disk)."""
        n, b = self.db.execute("SELECT COUNT(*), COALESCE(SUM(bytes),0) FROM segments").fetchone()
        return int(n), int(b)

    def unpaired_segment_ids(self, limit: int = 100000) -> list[tuple[str, int]]:
        """(segment id, length) of the newest never-paired segments."""
        rows = self.db.execute("SELECT segment_id, length FROM segments WHERE times_paired=0 "
                               "ORDER BY received_at DESC LIMIT ?", (limit,)).fetchall()
        return [(r[0], int(r[1])) for r in rows]

    def count_unpaired(self) -> int:
        (n,) = self.db.execute("SELECT COUNT(*) FROM segments WHERE times_paired=0").fetchone()
        return int(n)

    def reusable_segment_ids(self, max_times_paired: int, limit: int) -> list[tuple[str, int]]:
        """(segment id, length) of the newest segments in fewer than ``max_times_paired`` pairs (0 = no cap)."""
        cap = max_times_paired if max_times_paired > 0 else 1 << 62
        rows = self.db.execute("SELECT segment_id, length FROM segments WHERE times_paired<? "
                               "ORDER BY received_at DESC LIMIT ?", (cap, limit)).fetchall()
        return [(r[0], int(r[1])) for r in rows]

    def evictable_segments(self, limit: int) -> list[SegmentRow]:
        """Oldest segments in no pair at all (never shown, never labelled)."""
        rows = self.db.execute("SELECT * FROM segments WHERE times_paired=0 ORDER BY received_at ASC LIMIT ?",
                               (limit,)).fetchall()
        return [_segment_row(r) for r in rows]

    def delete_segment(self, segment_id: str) -> None:
        self.db.execute("DELETE FROM segments WHERE segment_id=?", (segment_id,))

    def mark_paired(self, segment_id: str) -> None:
        self.db.execute("UPDATE segments SET times_paired=times_paired+1 WHERE segment_id=?", (segment_id,))

    # ------------------------------------------------------------ pairs and leases

    def insert_pair(self, p: PairRow) -> None:
        self.db.execute("INSERT INTO pairs VALUES (?,?,?,?,?,?,?,?)",
                        (p.pair_id, p.left_id, p.right_id, p.created_at, p.method, p.copies,
                         p.labels_count, p.closed))

    def pair(self, pair_id: str) -> PairRow | None:
        row = self.db.execute("SELECT * FROM pairs WHERE pair_id=?", (pair_id,)).fetchone()
        return PairRow(*row) if row else None

    def pair_exists(self, left_id: str, right_id: str) -> bool:
        row = self.db.execute("SELECT 1 FROM pairs WHERE (left_id=? AND right_id=?) OR (left_id=? AND right_id=?)",
                              (left_id, right_id, right_id, left_id)).fetchone()
        return row is not None

    def available_pair(self, labeller: str, now: float) -> PairRow | None:
        """Oldest open pair with no live lease that ``labeller`` has not labelled yet."""
        row = self.db.execute(
            "SELECT * FROM pairs p WHERE p.closed=0 "
            "AND NOT EXISTS (SELECT 1 FROM leases l WHERE l.pair_id=p.pair_id AND l.used=0 AND l.expires_at>?) "
            "AND NOT EXISTS (SELECT 1 FROM labels b WHERE b.pair_id=p.pair_id AND b.labeller=?) "
            "ORDER BY p.created_at ASC LIMIT 1", (now, labeller)).fetchone()
        return PairRow(*row) if row else None

    def count_open_unleased(self, now: float) -> int:
        (n,) = self.db.execute(
            "SELECT COUNT(*) FROM pairs p WHERE p.closed=0 AND NOT EXISTS "
            "(SELECT 1 FROM leases l WHERE l.pair_id=p.pair_id AND l.used=0 AND l.expires_at>?)", (now,)).fetchone()
        return int(n)

    def live_lease_of(self, labeller: str, now: float) -> LeaseRow | None:
        row = self.db.execute("SELECT * FROM leases WHERE labeller=? AND used=0 AND expires_at>? "
                              "ORDER BY issued_at DESC LIMIT 1", (labeller, now)).fetchone()
        return LeaseRow(*row) if row else None

    def live_leases_on(self, pair_id: str, now: float) -> list[LeaseRow]:
        rows = self.db.execute("SELECT * FROM leases WHERE pair_id=? AND used=0 AND expires_at>?",
                               (pair_id, now)).fetchall()
        return [LeaseRow(*r) for r in rows]

    def insert_lease(self, lease: LeaseRow) -> None:
        self.db.execute("INSERT INTO leases VALUES (?,?,?,?,?,?)",
                        (lease.lease_id, lease.pair_id, lease.labeller, lease.issued_at, lease.expires_at,
                         lease.used))

    def extend_lease(self, lease_id: str, expires_at: float) -> None:
        self.db.execute("UPDATE leases SET expires_at=? WHERE lease_id=?", (expires_at, lease_id))

    def lease(self, lease_id: str) -> LeaseRow | None:
        row = self.db.execute("SELECT * FROM leases WHERE lease_id=?", (lease_id,)).fetchone()
        return LeaseRow(*row) if row else None

    # ------------------------------------------------------------ labels and prefs

    def label(self, label_id: str) -> LabelRow | None:
        row = self.db.execute("SELECT * FROM labels WHERE label_id=?", (label_id,)).fetchone()
        return LabelRow(*row) if row else None

    def insert_label(self, lab: LabelRow) -> None:
        self.db.execute("INSERT INTO labels VALUES (?,?,?,?,?,?,?,?)",
                        (lab.label_id, lab.pair_id, lab.lease_id, lab.labeller, lab.choice, lab.mu,
                         lab.time_taken, lab.stored_at))

    def use_lease_and_count(self, lease_id: str | None, pair_id: str) -> None:
        if lease_id:
            self.db.execute("UPDATE leases SET used=1 WHERE lease_id=?", (lease_id,))
        self.db.execute("UPDATE pairs SET labels_count=labels_count+1, "
                        "closed=CASE WHEN labels_count+1>=copies THEN 1 ELSE 0 END WHERE pair_id=?", (pair_id,))

    def insert_pref(self, label_id: str, pair_id: str, left_id: str, right_id: str, mu: float) -> int:
        cur = self.db.execute("INSERT INTO prefs(label_id,pair_id,left_id,right_id,mu) VALUES (?,?,?,?,?)",
                              (label_id, pair_id, left_id, right_id, mu))
        return int(cur.lastrowid)

    def pref_of_label(self, label_id: str) -> PrefRow | None:
        row = self.db.execute("SELECT * FROM prefs WHERE label_id=?", (label_id,)).fetchone()
        return PrefRow(*row) if row else None

    def pref(self, seq: int) -> PrefRow:
        return PrefRow(*self.db.execute("SELECT * FROM prefs WHERE seq=?", (seq,)).fetchone())

    def prefs_since(self, seq: int, limit: int) -> list[PrefRow]:
        """Preferences with sequence number > ``seq``, oldest first."""
        rows = self.db.execute("SELECT * FROM prefs WHERE seq>? ORDER BY seq ASC LIMIT ?", (seq, limit)).fetchall()
        return [PrefRow(*r) for r in rows]

    def count_labels(self, labeller: str | None = None) -> int:
        if labeller is None:
            (n,) = self.db.execute("SELECT COUNT(*) FROM labels").fetchone()
        else:
            (n,) = self.db.execute("SELECT COUNT(*) FROM labels WHERE labeller=?", (labeller,)).fetchone()
        return int(n)

    def count_labels_by_choice(self) -> dict[str, int]:
        """Every label in the database by choice (thesis table 4.1)."""
        rows = self.db.execute("SELECT choice, COUNT(*) FROM labels GROUP BY choice").fetchall()
        return {choice: int(n) for choice, n in rows}

    def labelled_pairs_by_actor(self) -> list[tuple[str, str, str]]:
        """(left segment's actor, right segment's actor, choice) of every label, oldest first."""
        return self.db.execute(
            "SELECT sl.actor_id, sr.actor_id, l.choice FROM labels l JOIN pairs p ON p.pair_id=l.pair_id "
            "JOIN segments sl ON sl.segment_id=p.left_id JOIN segments sr ON sr.segment_id=p.right_id "
            "ORDER BY l.rowid").fetchall()

    def count_open_pairs(self) -> int:
        (n,) = self.db.execute("SELECT COUNT(*) FROM pairs WHERE closed=0").fetchone()
        return int(n)

    def double_labelled(self) -> list[tuple[str, str]]:
        """(choice, choice) of the first two labels of every pair labelled by two labellers."""
        rows = self.db.execute("SELECT pair_id, choice FROM labels WHERE pair_id IN "
                               "(SELECT pair_id FROM labels GROUP BY pair_id HAVING COUNT(DISTINCT labeller)>=2) "
                               "ORDER BY pair_id, stored_at").fetchall()
        by_pair: dict[str, list[str]] = {}
        for pair_id, choice in rows:
            by_pair.setdefault(pair_id, []).append(choice)
        return [(c[0], c[1]) for c in by_pair.values()]

    def all_labels(self) -> list[tuple[LabelRow, PairRow | None]]:
        rows = self.db.execute("SELECT * FROM labels ORDER BY rowid").fetchall()
        return [(LabelRow(*r), self.pair(r[1])) for r in rows]

    # ------------------------------------------------------------ JSON Lines export / import

    def export_jsonl(self, path: str | Path) -> int:
        """One line per label: the label, its pair's two segment ids and its preference seq (if any)."""
        n = 0
        with open(path, "w") as out:
            for lab, pair in self.all_labels():
                pref = self.pref_of_label(lab.label_id)
                out.write(json.dumps({
                    "label_id": lab.label_id, "pair_id": lab.pair_id, "lease_id": lab.lease_id,
                    "left_segment_id": pair.left_id if pair else None,
                    "right_segment_id": pair.right_id if pair else None,
                    "choice": lab.choice, "mu": lab.mu, "labeller": lab.labeller,
                    "time_taken_s": lab.time_taken, "stored_at": lab.stored_at,
                    "seq": pref.seq if pref else None}) + "\n")
                n += 1
        return n


class _Txn:
    def __init__(self, db: sqlite3.Connection):
        self.db = db

    def __enter__(self):
        self.db.execute("BEGIN IMMEDIATE")
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.db.execute("COMMIT")
        else:
            self.db.execute("ROLLBACK")
        return False


def _segment_row(row) -> SegmentRow:
    r = list(row)
    r[6] = np.frombuffer(r[6], np.float32).copy()
    return SegmentRow(*r)
