"""Per-stream order of incoming trajectory chunks: repeats are dropped, rewinds counted.

Each (actor, env) stream numbers its chunks 0, 1, 2, ... (``TrajChunk.chunk_index``). A chunk whose index equals
the last one seen on its stream is a repeat (a re-delivery or a forgery): training on it twice would weigh
those steps double, so it is rejected. An index below the last one means the actor restarted (or chunks were
reordered): the chunk is kept, counted, and the stream continues from it (the critic's carried state
restarts there, see ``learner/replay.py``).
"""
from __future__ import annotations


class ChunkOrder:
    def __init__(self, max_streams: int = 100_000):
        self._last: dict[str, int] = {}
        self.max_streams = max_streams

    def check(self, stream: str, index: int) -> str:
        """"next", "gap" (chunks skipped), "repeat" (reject) or "rewound"; records ``index`` unless a repeat."""
        last = self._last.get(stream)
        if last is not None and index == last:
            return "repeat"
        if len(self._last) >= self.max_streams and stream not in self._last:
            self._last.pop(next(iter(self._last)))
        self._last[stream] = index
        if last is None or index == last + 1:
            return "next"
        return "gap" if index > last else "rewound"
