"""Data-parallel PPG on torch.distributed: N ranks, each training on its share of every minibatch.

Rank 0 is the learner service (Zenoh, chunk intake, reward scoring, publishing, checkpoints); ranks 1…N−1 have
no Zenoh at all. Per iteration rank 0 runs ``prepare`` (critic and prior forwards, GAE: ~10 % of an iteration)
and broadcasts the prepared batch; every rank then runs the same policy, value and aux phases with the same
shuffles (one seed), each forwarding and backpropagating its ``1/N`` of each minibatch's chunks. Before the
gradient clip the gradients are averaged (one ``all_reduce`` per bucket of ``GRAD_BUCKET_NUMEL``), so with
equal shards (``learner.minibatch_chunks`` divisible by ``learner.world_size``, checked at start) every rank
steps with the gradient of the whole minibatch — the mean of per-shard means of equally long chunks is the
minibatch mean — and all ranks hold the same parameters after each step (checked after every iteration:
``ranks_in_step``). Value normalisers are updated from the whole batch on every rank.

This is what ``torch.nn.parallel.DistributedDataParallel`` does, without its wrapper: the wrapper would rename
the state_dict keys the weights blob and checkpoints use, hide the model's own methods (``initial_state``, the
value head's normaliser), need ``find_unused_parameters`` because the policy phase leaves the value head
unused, and could not carry the collective stop flag below. What it would add is overlapping the all-reduce
with backward.

A stop (SIGTERM on rank 0) mid-iteration must stop every rank at the same optimiser step: the flag travels
with each step's gradient reduction, so all ranks raise :class:`IterationInterrupted` together.

Nothing is pickled between ranks: a broadcast is a JSON skeleton plus one byte buffer holding every tensor.
"""
from __future__ import annotations

import datetime
import json
import logging
import math

import torch
import torch.distributed as dist
from torch import nn

from learner.ppg import PPGLearner
from learner.replay import ChunkBatch

log = logging.getLogger("hppg.learner.data_parallel")
GRAD_BUCKET_NUMEL = 1 << 25          # 32 Mi elements (128 MiB fp32) per all_reduce
COLLECTIVE_TIMEOUT = datetime.timedelta(days=7)   # rank 0 may wait for chunks or labels for hours
_DTYPES = {str(d): d for d in (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool,
                               torch.float16, torch.bfloat16, torch.float32, torch.float64)}


class RanksReleased(Exception):
    """Raised on ranks > 0 when rank 0 announces the end of training."""


def backend_for(device: str, backend: str = "auto") -> str:
    if backend != "auto":
        return backend
    return "nccl" if str(device).startswith("cuda") else "gloo"


def init_group(rank: int, world_size: int, address: str, backend: str) -> None:
    """Join the process group at ``address`` (host:port of rank 0's TCP store)."""
    dist.init_process_group(backend, init_method=f"tcp://{address}", rank=rank, world_size=world_size,
                            timeout=COLLECTIVE_TIMEOUT)


# ------------------------------------------------------------------ broadcasting plain trees of tensors

def _skeleton(node, tensors: list[torch.Tensor]):
    """JSON-able skeleton of a tree of dicts/lists/tuples/tensors/numbers/str/None; tensors go to ``tensors``."""
    if isinstance(node, torch.Tensor):
        tensors.append(node.detach())
        return {"t": len(tensors) - 1}
    if isinstance(node, dict):
        return {"d": [[k, _skeleton(v, tensors)] for k, v in node.items()]}   # keeps int keys int
    if isinstance(node, tuple):
        return {"tuple": [_skeleton(v, tensors) for v in node]}
    if isinstance(node, list):
        return {"list": [_skeleton(v, tensors) for v in node]}
    if node is None or isinstance(node, (bool, int, float, str)):
        return {"v": node}
    raise TypeError(f"cannot broadcast a {type(node).__name__}")


def _rebuild(skel, tensors: list[torch.Tensor]):
    if "t" in skel:
        return tensors[skel["t"]]
    if "d" in skel:
        return {k: _rebuild(v, tensors) for k, v in skel["d"]}
    if "tuple" in skel:
        return tuple(_rebuild(v, tensors) for v in skel["tuple"])
    if "list" in skel:
        return [_rebuild(v, tensors) for v in skel["list"]]
    return skel["v"]


def _bytes_of(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8)


def broadcast_tree(tree, comm_device: torch.device, src: int = 0):
    """``tree`` from rank ``src`` to every rank (the others pass None); received tensors are on the CPU.

    Three broadcasts: the two lengths, the JSON header (skeleton + each tensor's dtype, shape), the bytes."""
    if dist.get_rank() == src:
        tensors: list[torch.Tensor] = []
        skeleton = _skeleton(tree, tensors)
        specs = [[str(t.dtype), list(t.shape)] for t in tensors]
        header = json.dumps({"skeleton": skeleton, "specs": specs}).encode()
        payload = torch.cat([_bytes_of(t) for t in tensors]) if tensors else torch.empty(0, dtype=torch.uint8)
        dist.broadcast(torch.tensor([len(header), payload.numel()], dtype=torch.int64, device=comm_device), src)
        dist.broadcast(torch.frombuffer(bytearray(header), dtype=torch.uint8).to(comm_device), src)
        if payload.numel():
            dist.broadcast(payload.to(comm_device), src)
        return tree
    lengths = torch.zeros(2, dtype=torch.int64, device=comm_device)
    dist.broadcast(lengths, src)
    header_buf = torch.empty(int(lengths[0]), dtype=torch.uint8, device=comm_device)
    dist.broadcast(header_buf, src)
    header = json.loads(bytes(header_buf.cpu().numpy()))
    payload = torch.empty(int(lengths[1]), dtype=torch.uint8, device=comm_device)
    if payload.numel():
        dist.broadcast(payload, src)
    payload = payload.cpu()
    tensors, offset = [], 0
    for dtype_name, shape in header["specs"]:
        dtype = _DTYPES[dtype_name]
        size = math.prod(shape) * torch.empty(0, dtype=dtype).element_size()
        tensors.append(payload[offset:offset + size].clone().view(dtype).reshape(shape))
        offset += size
    return _rebuild(header["skeleton"], tensors)


# ------------------------------------------------------------------ the data-parallel learner

class DataParallelPPG(PPGLearner):
    """A :class:`PPGLearner` that is one rank of a data-parallel group (see the module docstring).

    All ranks call :meth:`iteration`; rank 0 with the chunks and rewards, the others with ``None`` (they get the
    prepared batch from rank 0, or :class:`RanksReleased` once rank 0 calls :meth:`release_ranks`).
    ``local_stop`` is this rank's own stop request (rank 0: the node's stop event); ``stop_requested`` is the
    group's, agreed at every optimiser step.
    """

    def __init__(self, *args, rank: int, world_size: int, **kwargs):
        super().__init__(*args, **kwargs)
        if self.cfg.minibatch_chunks % world_size:
            raise ValueError(f"learner.minibatch_chunks={self.cfg.minibatch_chunks} must be divisible by "
                             f"learner.world_size={world_size}")
        self.rank, self.world_size = rank, world_size
        self.comm_device = self.device if dist.get_backend() == "nccl" else torch.device("cpu")
        self.local_stop = lambda: False
        self._stop_agreed = False
        self.stop_requested = lambda: self._stop_agreed
        self.ranks_in_step = True          # parameters equal on every rank after the last iteration
        self.iterations_out_of_step = 0

    def _minibatches(self, n_chunks: int) -> list[torch.Tensor]:
        # the same shuffle on every rank (same generator); rank r takes the r-th of N equal parts
        return [idx.tensor_split(self.world_size)[self.rank] for idx in super()._minibatches(n_chunks)]

    def reduce_gradients(self, params: list[nn.Parameter]) -> None:
        grads = [p.grad for p in params if p.grad is not None]   # the same params on every rank (same graph)
        for start, end in _buckets([g.numel() for g in grads], GRAD_BUCKET_NUMEL):
            bucket = grads[start:end]
            flat = torch.cat([g.reshape(-1) for g in bucket])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            flat /= self.world_size
            offset = 0
            for g in bucket:
                g.copy_(flat[offset:offset + g.numel()].view_as(g))
                offset += g.numel()
        stop = torch.tensor([1.0 if self.local_stop() else 0.0], device=self.comm_device)
        dist.all_reduce(stop, op=dist.ReduceOp.MAX)
        self._stop_agreed = bool(stop.item() > 0)

    def prepare(self, chunks, rewards_t) -> ChunkBatch:
        if self.rank == 0:
            batch = super().prepare(chunks, rewards_t)
            broadcast_tree({"cmd": "train", "tensors": batch.tensors, "states": batch.states}, self.comm_device)
            return batch
        got = broadcast_tree(None, self.comm_device)
        if got["cmd"] != "train":
            raise RanksReleased()
        return ChunkBatch(got["tensors"], got["states"])

    def release_ranks(self) -> None:
        """Rank 0: tell ranks > 0 that training is over (they return from their loop)."""
        broadcast_tree({"cmd": "stop"}, self.comm_device)

    def sync_from_rank0(self) -> None:
        """Every rank takes rank 0's whole learner state (models, optimisers, counters): at start and resume."""
        state = broadcast_tree(self.state_dict() if self.rank == 0 else None, self.comm_device)
        if self.rank != 0:
            self.load_state_dict(state)

    def finish_iteration(self) -> int:
        version = super().finish_iteration()
        self.ranks_in_step = self.check_in_step()
        if not self.ranks_in_step:
            self.iterations_out_of_step += 1
            log.error("rank %d: the ranks' parameters differ after version %d", self.rank, version)
        return version

    @torch.no_grad()
    def check_in_step(self) -> bool:
        """True when every rank's policy and critic parameters are bitwise equal (compared by checksum)."""
        sums = [torch.stack([p.double().sum(), (p.double() ** 2).sum()])
                for model in (self.policy, self.critic) for p in model.parameters()]
        mine = torch.stack(sums).sum(0).to(self.comm_device)
        every = [torch.zeros_like(mine) for _ in range(self.world_size)]
        dist.all_gather(every, mine)
        return all(torch.equal(every[0], other) for other in every[1:])


def _buckets(sizes: list[int], cap: int) -> list[tuple[int, int]]:
    """Consecutive index ranges whose sizes sum to at most ``cap`` (a single larger item gets its own)."""
    out, start, total = [], 0, 0
    for i, size in enumerate(sizes):
        if total and total + size > cap:
            out.append((start, i))
            start, total = i, 0
        total += size
    if start < len(sizes):
        out.append((start, len(sizes)))
    return out

