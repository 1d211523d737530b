"""VPT files: the restricted .model unpickler, .weights via torch.load(weights_only=True), VPT-format saving."""
from __future__ import annotations

import importlib.util
import os
import pickle
import pickletools

import pytest
import torch

from common.models.vpt import load_vpt
from common.models.vpt_files import (Gym3StandIn, ModelFileError, ModelSpec, read_model_file, read_weights,
                                     restricted_loads, save_weights, write_model_file)
from tests.vpt_helpers import max_diff, random_frames, reference_dir, tiny_kwargs, tiny_policy



@pytest.fixture(autouse=True)
def _no_grad():
    """These tests compare forward passes; gradients stay off here only (grad mode is process-global)."""
    with torch.no_grad():
        yield


def test_reads_real_1x_and_3x_model_files_without_gym3():
    assert importlib.util.find_spec("gym3") is None  # the stand-ins are what makes this work
    spec1 = read_model_file(reference_dir() / "foundation-model-1x.model")
    kw = spec1.policy_kwargs
    assert spec1.version == 6616 and spec1.pi_head_kwargs == {"temperature": 1.0}
    assert (kw["hidsize"], kw["impala_width"], kw["attention_heads"]) == (1024, 4, 8)
    assert (kw["attention_memory_size"], kw["timesteps"], kw["n_recurrence_layers"]) == (256, 128, 4)
    assert kw["init_norm_kwargs"] == {"batch_norm": False, "group_norm_groups": 1}
    assert spec1.action_heads == {"buttons": 8641, "camera": 121}
    spec3 = read_model_file(reference_dir() / "foundation-model-3x.model")
    assert spec3.version == 4981 and spec3.pi_head_kwargs == {"temperature": 3.0}
    assert (spec3.policy_kwargs["hidsize"], spec3.policy_kwargs["impala_width"],
            spec3.policy_kwargs["attention_heads"]) == (3072, 12, 24)


def test_gym3_objects_become_inert_stand_ins():
    data = (reference_dir() / "foundation-model-1x.model").read_bytes()
    d = restricted_loads(data)
    ac_space = d["extra_args"]["ac_space"]
    assert isinstance(ac_space, Gym3StandIn) and type(ac_space).__name__ == "DictType"
    assert ac_space._n2t["camera"].eltype.n == 121 and ac_space._n2t["buttons"].shape == (1,)
    globals_used = {arg for op, arg, _ in pickletools.genops(data) if op.name == "SHORT_BINUNICODE"
                    and arg in ("gym3.types", "DictType", "TensorType", "Discrete")}
    assert globals_used == {"gym3.types", "DictType", "TensorType", "Discrete"}


class _Exploit:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"echo pwned > {self.path}",))


@pytest.mark.parametrize("payload", ["os.system", "builtins.eval", "gym3.types.Other", "torch.tensor"])
def test_refuses_anything_else_with_a_clear_error(tmp_path, payload):
    marker = tmp_path / "pwned"
    if payload == "os.system":
        data = pickle.dumps({"model": _Exploit(marker)})
        expected = "system"
    elif payload == "builtins.eval":
        data = b"cbuiltins\neval\n(V__import__('os').system('touch " + str(marker).encode() + b"')\ntR."
        expected = "builtins.eval"
    elif payload == "gym3.types.Other":
        data = b"cgym3.types\nOther\n)R."
        expected = "gym3.types.Other"
    else:
        data = pickle.dumps(torch.zeros(2))
        expected = "torch"
    path = tmp_path / "evil.model"
    path.write_bytes(data)
    with pytest.raises(ModelFileError, match=expected.replace(".", r"\.")):
        read_model_file(path)
    assert not marker.exists()


def test_corrupt_and_foreign_model_files_fail_clearly(tmp_path):
    good = (reference_dir() / "foundation-model-1x.model").read_bytes()
    (tmp_path / "cut.model").write_bytes(good[:300])
    with pytest.raises(ModelFileError, match="cannot unpickle"):
        read_model_file(tmp_path / "cut.model")
    (tmp_path / "plain.model").write_bytes(pickle.dumps({"hello": [1, 2.0, "x"]}))
    with pytest.raises(ModelFileError, match="not a VPT .model file"):
        read_model_file(tmp_path / "plain.model")
    with pytest.raises(ModelFileError, match="cannot read"):
        read_model_file(tmp_path / "missing.model")


def _write_tiny(tmp_path, policy, temperature=1.0):
    model = tmp_path / "tiny.model"
    write_model_file(model, ModelSpec(policy.policy_kwargs, {"temperature": temperature}, dict(policy.action_heads)))
    return model


@pytest.mark.parametrize("suffix", [".weights", ".safetensors"])
def test_weights_round_trip_gives_identical_outputs(tmp_path, suffix):
    policy = tiny_policy(seed=3)
    model = _write_tiny(tmp_path, policy)
    weights = tmp_path / f"tiny{suffix}"
    save_weights(policy, weights)
    if suffix == ".weights":  # VPT format: a plain state_dict that torch.load(weights_only=True) accepts
        assert set(torch.load(weights, weights_only=True)) == set(policy.state_dict())
    loaded = load_vpt(model, weights)
    assert not loaded.training
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    frames, first = random_frames(2, 5), torch.zeros(2, 5, dtype=torch.bool)
    a, _ = policy(frames, first, policy.initial_state(2))
    b, _ = loaded(frames, first, loaded.initial_state(2))
    assert max_diff(a.logp, b.logp) == 0.0 and torch.equal(a.value, b.value)


def test_1x_weights_round_trip_strict(tmp_path):
    model = reference_dir() / "foundation-model-1x.model"
    policy = load_vpt(model)
    weights = tmp_path / "1x.weights"
    save_weights(policy, weights)
    loaded = load_vpt(model, weights)
    frame = torch.randint(0, 256, (1, 1, 128, 128, 3), dtype=torch.uint8)
    first = torch.zeros(1, 1, dtype=torch.bool)
    a, _ = policy(frame, first, policy.initial_state(1))
    b, _ = loaded(frame, first, loaded.initial_state(1))
    assert max_diff(a.logp, b.logp) == 0.0


def test_temperature_from_file_and_override(tmp_path):
    policy = tiny_policy()
    model = _write_tiny(tmp_path, policy, temperature=3)
    assert load_vpt(model).temperature == 3.0
    assert load_vpt(model, temperature=0.5).temperature == 0.5


def test_mismatched_weights_are_refused_with_the_key(tmp_path):
    policy = tiny_policy()
    model = _write_tiny(tmp_path, policy)
    state = policy.state_dict()
    wrong_shape = dict(state, **{"net.final_ln.weight": torch.zeros(5)})
    torch.save(wrong_shape, tmp_path / "shape.weights")
    with pytest.raises(ModelFileError, match="net.final_ln.weight"):
        load_vpt(model, tmp_path / "shape.weights")
    missing = {k: v for k, v in state.items() if k != "net.lastlayer.layer.weight"}
    torch.save(missing, tmp_path / "missing.weights")
    with pytest.raises(ModelFileError, match="net.lastlayer.layer.weight"):
        load_vpt(model, tmp_path / "missing.weights")
    torch.save(dict(state, extra=torch.zeros(1)), tmp_path / "extra.weights")
    with pytest.raises(ModelFileError, match="extra"):
        load_vpt(model, tmp_path / "extra.weights")
    with pytest.raises(ModelFileError, match="not found"):
        read_weights(tmp_path / "nope.weights")


def test_weights_without_value_head_keep_a_fresh_one(tmp_path):
    policy = tiny_policy()
    model = _write_tiny(tmp_path, policy)
    torch.save({k: v for k, v in policy.state_dict().items() if not k.startswith("value_head.")},
               tmp_path / "novalue.weights")
    loaded = load_vpt(model, tmp_path / "novalue.weights")
    assert torch.equal(loaded.state_dict()["pi_head.buttons.linear_layer.weight"],
                       policy.state_dict()["pi_head.buttons.linear_layer.weight"])
    assert loaded.value_head.normalizer.debiasing_term.item() == 0.0


def test_weights_file_with_code_is_refused(tmp_path):
    path = tmp_path / "evil.weights"
    torch.save({"w": torch.zeros(1), "x": _Exploit(tmp_path / "pwned")}, path)
    with pytest.raises(ModelFileError, match="weights_only"):
        read_weights(path)
    assert not (tmp_path / "pwned").exists()


def test_tiny_kwargs_written_model_file_reads_back(tmp_path):
    kw = tiny_kwargs()
    write_model_file(tmp_path / "m.model", ModelSpec(kw, {"temperature": 2.0}, {"action": 17}))
    spec = read_model_file(tmp_path / "m.model")
    assert spec.policy_kwargs == kw and spec.pi_head_kwargs == {"temperature": 2.0}
    assert spec.action_heads == {"action": 17}


def test_factory_builds_from_model_and_weights_files(tmp_path):
    import gymnasium as gym
    from common.config import PolicyConfig
    from common.models.factory import make_policy
    policy = tiny_policy(seed=4, action_heads={"action": 6})
    model = _write_tiny(tmp_path, policy, temperature=2.0)
    save_weights(policy, tmp_path / "w.weights")
    cfg = PolicyConfig(arch="vpt", model_file=str(model), weights_file=str(tmp_path / "w.weights"))
    built = make_policy(cfg, gym.spaces.Discrete(6)).eval()
    assert built.temperature == 2.0
    assert all(torch.equal(built.state_dict()[k], v) for k, v in policy.state_dict().items())
    cfg.temperature = 0.7
    assert make_policy(cfg, gym.spaces.Discrete(6)).temperature == 0.7
    with pytest.raises(ValueError, match="action heads"):
        make_policy(cfg, gym.spaces.Discrete(5))
