"""Weights are held only once they loaded and passed their checks (issue 16's audit: forged or broken blobs)."""
from __future__ import annotations

import json

import pytest
import torch

from actors.service import load_policy_blob
from common.transport import WeightsFollower, WeightsPublisher, wait_for
from common.wire import WeightsPart, WeightsPartRequest
from common.weights_blob import WeightsBlobError, pack_state, read_metadata, unpack_state
from reward_service.ensemble import RewardEnsemble
from reward_service.normalise import RewardNormaliser
from reward_service.scoring import RewardScorer, RewardWeightsError, export_weights
from tests.bus import wait_served

TINY = {"input_hw": 16, "channels": [8, 16], "hidden": 32}


def _policy_blob(policy: torch.nn.Module, fill: float | None = None) -> bytes:
    state = {k: (torch.full_like(v, fill) if fill is not None else v) for k, v in policy.state_dict().items()}
    return pack_state(state, {"kind": "policy"})


def _loader(policy):
    def load(blob):
        load_policy_blob(policy, blob.blob)
        return blob.version
    return load


def test_a_garbage_blob_at_a_huge_version_does_not_hide_the_real_updates(bus):
    """The follower used to record 2**61 before the blob was checked, so every real version looked older."""
    learner, forger, actor = bus.node("learner", "l0"), bus.node("mallory", "m0"), bus.node("actor", "a0")
    real, forged = WeightsPublisher(learner, "policy"), WeightsPublisher(forger, "policy")
    policy = torch.nn.Linear(4, 2)
    forged.publish(2 ** 61, b"not safetensors at all")
    real.publish(1, _policy_blob(policy, 0.5))
    follower = WeightsFollower(actor, "policy")
    both = WeightsPartRequest(kind="policy", version=0, offset=0)
    assert wait_for(lambda: len(actor.query(actor.keys.weights_latest("policy"), both, WeightsPart,
                                        every_queryable=True)) == 2, 10)
    got = [follower.poll(force_query=True, load=_loader(policy)) for _ in range(2)]
    assert got == [None, 1]                                   # the forged one refused, then the real v1 loaded
    assert follower.held_version == 1 and torch.all(policy.weight == 0.5)
    assert actor.counters.get("rejected_cause/weights/weights_unusable") == 1
    real.publish(2, _policy_blob(policy, 0.25))
    assert wait_for(lambda: follower.poll(load=_loader(policy)) == 2, 10)
    assert torch.all(policy.weight == 0.25)


def test_nan_policy_weights_are_refused_and_leave_the_policy_as_it_was(bus):
    learner, actor = bus.node("learner", "l0"), bus.node("actor", "a0")
    publisher, follower = WeightsPublisher(learner, "policy"), WeightsFollower(actor, "policy")
    policy = torch.nn.Linear(4, 2)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    publisher.publish(7, _policy_blob(policy, float("nan")))
    assert wait_served(actor, actor.keys.weights_latest("policy"))
    assert follower.poll(force_query=True, load=_loader(policy)) is None
    assert actor.counters.get("rejected_cause/weights/weights_unusable") == 1
    assert follower.held_version == -1 and all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    with pytest.raises(WeightsBlobError, match="non-finite"):
        load_policy_blob(policy, _policy_blob(policy, float("inf")))


def test_a_blob_announced_above_the_size_cap_is_refused_before_any_buffer_is_allocated(bus):
    learner, actor = bus.node("learner", "l0"), bus.node("actor", "a0")
    publisher = WeightsPublisher(learner, "policy")
    publisher.publish(3, b"x" * 100)
    follower = WeightsFollower(actor, "policy", max_bytes=50)
    assert wait_served(actor, actor.keys.weights_latest("policy"))
    assert follower.poll(force_query=True) is None
    assert actor.counters.get("rejected_cause/weights/pieces") == 1 and follower.held_version == -1


def _reward_blob(norm_edit=None, meta_edit=None) -> bytes:
    ensemble = RewardEnsemble("small", TINY, 2)
    blob = export_weights(ensemble, RewardNormaliser(2), version=4, pref_seq=9)
    tensors, meta = unpack_state(blob)
    meta = dict(meta)
    if norm_edit:
        norm = json.loads(meta["norm"])
        norm.update(norm_edit)
        meta["norm"] = json.dumps(norm)
    meta.update(meta_edit or {})
    return pack_state({k: v.clone() for k, v in tensors.items()}, meta)


@pytest.mark.parametrize("edit", [{"target_std": float("nan")}, {"target_std": 1e300}, {"target_std": -1.0},
                                  {"std": [1e-300, 1.0]}, {"std_ens": float("inf")}])
def test_reward_weights_with_an_insane_normaliser_are_refused(edit):
    RewardScorer.from_weights(_reward_blob())                     # the unedited blob loads
    with pytest.raises(RewardWeightsError, match="normalisation|metadata"):
        RewardScorer.from_weights(_reward_blob(norm_edit=edit))


def _peak_rss_growth(fn) -> int:
    with open("/proc/self/clear_refs", "w") as f:                 # restart the peak-RSS mark
        f.write("5")

    def rss(field):
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith(field))
    before = rss("VmRSS")
    fn()
    return rss("VmHWM") - before


def test_reward_metadata_cannot_size_an_allocation_beyond_the_blob():
    """arch_kwargs claiming a 512 MiB hidden layer for a tiny blob: refused on the meta device, nothing
    allocated (the ensemble used to be built, and 5 GiB allocated, before load_state_dict saw the mismatch)."""
    huge = dict(TINY, hidden=512 * 1024)                          # 256 features x 512k = 128 M floats
    blob = _reward_blob(meta_edit={"arch_kwargs": json.dumps(huge)})
    assert json.loads(read_metadata(blob)["arch_kwargs"])["hidden"] == 512 * 1024

    def load():
        with pytest.raises(RewardWeightsError, match="do not match"):
            RewardScorer.from_weights(blob)
    assert _peak_rss_growth(load) < 64 * 2 ** 20
