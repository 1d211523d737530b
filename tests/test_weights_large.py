"""Weights of the biggest VPT (3x, fp32 state dict ≈ 2.1 GB, over the 1 GiB message cap) reach a follower
through a real router, in pieces, digest-checked, and the receiving side holds one copy of the blob."""
from __future__ import annotations

import pytest
import torch

from common.transport import WeightsFollower, WeightsPublisher
from common.weights_blob import pack_state, unpack_state
from common.wire import MAX_MESSAGE_BYTES
from tests.bus import wait_served
from tests.vpt_helpers import reference_dir


def _rss_bytes(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise KeyError(field)


@pytest.mark.timeout(900)   # ~2 GB built, hashed twice and moved: tens of seconds alone, minutes on a busy host
def test_3x_foundation_weights_travel_in_pieces_with_one_copy_on_the_receiving_side(bus):
    from common.models.vpt import build_vpt
    from common.models.vpt_files import read_model_file
    with torch.device("meta"):                                              # the real 3x modules and shapes,
        policy = build_vpt(read_model_file(reference_dir() / "foundation-model-3x.model"))
    policy.to_empty(device="cpu")                                           # then a fast random init
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for t in policy.state_dict().values():
            t.copy_(torch.rand(t.shape, generator=generator)) if t.is_floating_point() else t.zero_()
    blob = pack_state(policy.state_dict(), {"version": "1", "kind": "policy"})
    assert len(blob) > MAX_MESSAGE_BYTES                                    # one message could never carry it
    probe = {name: float(t.float().sum()) for name, t in list(policy.state_dict().items())[:: 40]}
    publisher = WeightsPublisher(bus.node("learner", "l0"), "policy")
    publisher.publish(1, blob)
    actor = bus.node("actor", "a0")
    follower = WeightsFollower(actor, "policy")
    assert wait_served(actor, actor.keys.weights_latest("policy"))

    with open("/proc/self/clear_refs", "w") as f:                           # restart the peak-RSS mark
        f.write("5")
    before = _rss_bytes("VmRSS")
    got = follower.poll(force_query=True, timeout=60)
    assert got is not None and got.version == 1 and len(got.blob) == len(blob)
    tensors, meta = unpack_state(got.blob)                                  # views into the received buffer
    policy.load_state_dict(tensors, strict=True)                            # copied into the existing params
    growth = _rss_bytes("VmHWM") - before
    assert growth < 1.3 * len(blob), f"receiving {len(blob) / 2**30:.2f} GB grew RSS by {growth / 2**30:.2f} GB"
    assert meta["kind"] == "policy"
    for name, total in probe.items():
        assert float(policy.state_dict()[name].float().sum()) == total, name
