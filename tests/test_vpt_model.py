"""The VPT policy: OpenAI's architecture and numerics, memory/reset semantics, heads, the default Crafter size."""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.config import PolicyConfig
from common.models import policy_api
from common.models.factory import make_policy
from common.models.vpt import VPTPolicy, foundation_kwargs, load_vpt
from common.models.vpt_attention import N_BASIS
from tests.vpt_helpers import max_diff, random_frames, reference_dir, run_steps, tiny_policy



@pytest.fixture(autouse=True)
def _no_grad():
    """These tests compare forward passes; gradients stay off here only (grad mode is process-global)."""
    with torch.no_grad():
        yield


def test_1x_from_real_model_file_has_openai_keys_and_71m_params():
    policy = load_vpt(reference_dir() / "foundation-model-1x.model")
    sd = policy.state_dict()
    assert sum(p.numel() for p in policy.parameters()) == 70_998_654
    assert len(sd) == 134
    expected = {
        "net.img_process.cnn.stacks.0.firstconv.layer.weight": (64, 3, 3, 3),
        "net.img_process.cnn.stacks.0.firstconv.layer.bias": (64,),
        "net.img_process.cnn.stacks.1.firstconv.norm.weight": (64,),
        "net.img_process.cnn.stacks.2.blocks.1.conv1.layer.weight": (128, 128, 3, 3),
        "net.img_process.cnn.dense.norm.weight": (32768,),
        "net.img_process.cnn.dense.layer.weight": (256, 32768),
        "net.img_process.linear.layer.weight": (1024, 256),
        "net.recurrent_layer.blocks.3.mlp0.layer.weight": (4096, 1024),
        "net.recurrent_layer.blocks.3.mlp1.layer.bias": (1024,),
        "net.recurrent_layer.blocks.0.r.orc_block.q_layer.bias": (1024,),
        "net.recurrent_layer.blocks.0.r.orc_block.r_layer.weight": (80, 1024),
        "net.recurrent_layer.blocks.0.r.orc_block.b_nd": (10, 128),
        "net.lastlayer.layer.weight": (1024, 1024),
        "net.final_ln.bias": (1024,),
        "value_head.normalizer.debiasing_term": (),
        "pi_head.buttons.linear_layer.weight": (8641, 1024),
        "pi_head.camera.linear_layer.bias": (121,),
    }
    for key, shape in expected.items():
        assert tuple(sd[key].shape) == shape, key
    for absent in ("net.img_process.cnn.dense.layer.bias", "net.recurrent_layer.blocks.0.r.orc_block.k_layer.bias",
                   "net.recurrent_layer.blocks.0.mlp0.layer.bias", "net.img_process.cnn.stacks.1.firstconv.layer.bias"):
        assert absent not in sd
    assert not policy.training and policy.temperature == 1.0
    assert all(p.dtype == torch.float32 and p.device.type == "cpu" for p in policy.parameters())
    state = policy.initial_state(1)
    assert len(state) == 4 and state[0][1].shape == (1, 8, 128, 128) and not state[0][0].any()
    out, _ = policy(torch.zeros(1, 1, 128, 128, 3, dtype=torch.uint8), torch.zeros(1, 1, dtype=torch.bool), state)
    assert out.logp["buttons"].shape == (1, 1, 8641) and out.logp["camera"].shape == (1, 1, 121)
    assert torch.allclose(out.logp["buttons"].logsumexp(-1), torch.zeros(1, 1), atol=1e-5)
    assert out.value.shape == (1, 1)


@pytest.mark.parametrize("size,millions,heads", [("2x", 248.5, 16), ("3x", 532.5, 24)])
def test_2x_3x_parameter_counts_on_meta_device(size, millions, heads):
    """2x / 3x are too big for CI memory: count them without allocating."""
    with torch.device("meta"):
        policy = VPTPolicy(foundation_kwargs(size))
    n = sum(p.numel() for p in policy.parameters())
    assert abs(n / 1e6 - millions) < 0.1
    hid = policy.net.hidsize
    assert policy.state_dict()["net.recurrent_layer.blocks.0.r.orc_block.r_layer.weight"].shape == (10 * heads, hid)


def test_3x_model_file_describes_the_3x_size():
    from common.models.vpt_files import read_model_file
    spec = read_model_file(reference_dir() / "foundation-model-3x.model")
    assert {k: spec.policy_kwargs[k] for k in foundation_kwargs("3x")} == foundation_kwargs("3x")


def test_attention_layer_matches_naive_formula():
    """µP 1/d logits + Σ_n R·b_nd[n, lag] relative bias, masked to memory ∪ chunk, residual on the input."""
    policy = tiny_policy(memory_len=4, hidsize=8, heads=2, blocks=1)
    attn = policy.net.recurrent_layer.blocks[0].r
    blk = attn.orc_block
    b, t, m, e, h = 1, 3, 4, 8, 2
    x = torch.randn(b, t, e)
    valid = torch.tensor([[False, True, True, True]])
    k_mem, v_mem = torch.randn(b, m, e), torch.randn(b, m, e)   # OpenAI's layout (B, maxlen, E)
    first = torch.tensor([[False, False, True]])
    head_split = lambda z: z.reshape(b, m, h, e // h).transpose(1, 2)   # stored as (B, heads, maxlen, E/heads)
    out, (new_valid, new_k, new_v) = attn(x, first, (valid, head_split(k_mem), head_split(v_mem)))

    q, k_new, v_new = blk.q_layer(x), blk.k_layer(x), blk.v_layer(x)
    keys, values = torch.cat([k_mem, k_new], 1)[0], torch.cat([v_mem, v_new], 1)[0]
    r = blk.r_layer(x)[0]
    d = e // h
    expected = torch.zeros(t, e)
    for i in range(t):
        for head in range(h):
            sl = slice(head * d, (head + 1) * d)
            logits, vis = [], []
            for j in range(m + t):
                lag = m + i - j
                in_window = 0 <= lag < m
                if j < m:
                    visible = in_window and bool(valid[0, j]) and not first[0, :i + 1].any()
                else:
                    visible = in_window and not first[0, j - m + 1:i + 1].any()
                if visible:
                    rel = sum(r[i, head * N_BASIS + n] * blk.b_nd[n, lag] for n in range(N_BASIS))
                    logits.append(q[0, i, sl] @ keys[j, sl] / d + rel)
                    vis.append(j)
            w = torch.softmax(torch.stack(logits), 0)
            expected[i, sl] = sum(w[n] * values[j, sl] for n, j in enumerate(vis))
    expected = x[0] + blk.proj_layer(expected)
    assert torch.allclose(out[0], expected, atol=1e-5)
    assert torch.equal(new_k, head_split(torch.cat([k_mem, k_new], 1)[:, -m:]))
    # after a start at t=2 only the new episode's frame (the last one) stays valid
    assert new_valid.tolist() == [[False, False, False, True]]


def test_block_adds_attention_to_normalised_input():
    policy = tiny_policy(blocks=1)
    block = policy.net.recurrent_layer.blocks[0]
    x = torch.randn(2, 3, 32) * 3 + 1
    first = torch.zeros(2, 3, dtype=torch.bool)
    state = block.r.initial_state(2)
    out, _ = block(x, first, state)
    h = block.pre_r_ln(x)
    attn_out, _ = block.r(h, first, state)   # = h + Attn(h)
    assert torch.allclose(out, attn_out + block.mlp1(block.mlp0(attn_out)), atol=1e-6)


@pytest.mark.parametrize("memory_len", [8, 3])
def test_chunked_equals_step_by_step_across_resets_and_long_runs(memory_len):
    policy = tiny_policy(memory_len=memory_len)
    b, t = 2, 3 * memory_len + 7     # longer than the memory window
    frames = random_frames(b, t)
    state_c = policy.initial_state(b)
    state_s = policy.initial_state(b)
    for chunk, f0 in [(slice(0, t), (False, False)), (slice(0, 9), (True, False)), (slice(0, 1), (False, True))]:
        fr = frames[:, chunk]
        first = torch.zeros(fr.shape[:2], dtype=torch.bool)
        first[:, 0] = torch.tensor(f0)
        out_c, state_c = policy(fr, first, state_c)
        logp_s, value_s, state_s = run_steps(policy, fr, first, state_s)
        assert max_diff(out_c.logp, logp_s) < 1e-5
        assert (out_c.value - value_s).abs().max() < 1e-5
    for a, c in zip(policy_api.flatten_state(state_c), policy_api.flatten_state(state_s)):
        assert torch.allclose(a.float(), c.float(), atol=1e-5)


def test_mid_chunk_reset_equals_two_halves_run_separately():
    policy = tiny_policy()
    frames = random_frames(2, 20)
    first = torch.zeros(2, 20, dtype=torch.bool)
    first[0, 8] = True        # element 0 starts a new episode at t=8; element 1 does not
    out, state = policy(frames, first, policy.initial_state(2))

    out_a, _ = policy(frames[:1, :8], first[:1, :8], policy.initial_state(1))
    out_b, state_b = policy(frames[:1, 8:], first[:1, 8:], policy.initial_state(1))
    assert max_diff({k: v[:1, :8] for k, v in out.logp.items()}, out_a.logp) < 1e-5
    assert max_diff({k: v[:1, 8:] for k, v in out.logp.items()}, out_b.logp) < 1e-5
    assert torch.allclose(out.value[:1, 8:], out_b.value, atol=1e-5)
    out_1, _ = policy(frames[1:], first[1:], policy.initial_state(1))   # the other element is unaffected
    assert max_diff({k: v[1:] for k, v in out.logp.items()}, out_1.logp) < 1e-5

    more = random_frames(2, 5, seed=7)   # the memory carried on is the second half's
    no_first = torch.zeros(2, 5, dtype=torch.bool)
    cont, _ = policy(more, no_first, state)
    cont_b, _ = policy(more[:1], no_first[:1], state_b)
    assert max_diff({k: v[:1] for k, v in cont.logp.items()}, cont_b.logp) < 1e-5


def test_first_false_from_initial_state_ignores_the_zero_memory():
    policy = tiny_policy()
    frames = random_frames(1, 6)
    out_f, _ = policy(frames, torch.zeros(1, 6, dtype=torch.bool), policy.initial_state(1))
    first = torch.zeros(1, 6, dtype=torch.bool)
    first[0, 0] = True
    out_t, _ = policy(frames, first, policy.initial_state(1))
    assert max_diff(out_f.logp, out_t.logp) < 1e-6


def test_memory_window_is_clipped():
    """Each step attends to itself + memory_len-1 past frames per layer; older frames have no influence."""
    m, blocks = 5, 2
    policy = tiny_policy(memory_len=m, blocks=blocks)
    frames = random_frames(1, 20)
    changed = frames.clone()
    changed[0, 0] = 255 - changed[0, 0]
    first = torch.zeros(1, 20, dtype=torch.bool)
    out, _ = policy(frames, first, policy.initial_state(1))
    out2, _ = policy(changed, first, policy.initial_state(1))
    diff = (out.logp["buttons"] - out2.logp["buttons"]).abs().amax(-1)[0]
    reach = blocks * (m - 1)
    assert diff[1] > 1e-4 and diff[reach] > 1e-6
    assert diff[reach + 1:].max() < 1e-6


def test_temperature_divides_logits():
    policy = tiny_policy()
    frames = random_frames(2, 4)
    first = torch.zeros(2, 4, dtype=torch.bool)
    out1, _ = policy(frames, first, policy.initial_state(2))
    policy.temperature = 2.5
    out2, _ = policy(frames, first, policy.initial_state(2))
    for k in out1.logp:
        assert torch.allclose(out2.logp[k], F.log_softmax(out1.logp[k] / 2.5, -1), atol=1e-5)
    assert torch.equal(out1.value, out2.value)
    with pytest.raises(ValueError):
        policy.temperature = 0


def test_value_is_denormalised_by_the_ewma_statistics():
    policy = tiny_policy()
    out, _ = policy(random_frames(1, 3), torch.zeros(1, 3, dtype=torch.bool), policy.initial_state(1))
    mean, var = 0.3 / 0.5, 2.0 / 0.5 - (0.3 / 0.5) ** 2
    assert torch.allclose(out.value, out.value_normalized * math.sqrt(var) + mean, atol=1e-6)
    fresh = policy.value_head.normalizer.__class__()
    assert torch.allclose(fresh.denormalize(torch.tensor([2.0])), torch.tensor([0.2]))  # var clamped at 1e-2
    norm = policy.value_head.normalizer
    before = norm.debiasing_term.item()
    norm.update(torch.tensor([[1.0, 3.0]]))
    assert norm.debiasing_term.item() == pytest.approx(before * 0.99999 + 1e-5)
    assert norm.running_mean.item() == pytest.approx(0.3 * 0.99999 + 2.0 * 1e-5)


def test_state_ships_as_arrays_and_stacks():
    policy = tiny_policy()
    frames = random_frames(2, 7)
    first = torch.zeros(2, 7, dtype=torch.bool)
    _, state = policy(frames, first, policy.initial_state(2))
    arrays = policy.state_to_arrays(state)
    assert all(isinstance(a, np.ndarray) and a.shape[0] == 2 for a in arrays)
    restored = policy.state_from_arrays(arrays)
    row0, row1 = policy_api.index_state(restored, slice(0, 1)), policy_api.index_state(restored, slice(1, 2))
    stacked = policy_api.cat_states([row0, row1])
    nxt = random_frames(2, 3, seed=5)
    a, _ = policy(nxt, first[:, :3], state)
    b, _ = policy(nxt, first[:, :3], stacked)
    assert max_diff(a.logp, b.logp) == 0.0


def test_bad_inputs_raise_clear_errors():
    policy = tiny_policy()
    with pytest.raises(ValueError, match="frames must be"):
        policy(torch.zeros(1, 1, 8, 8, 3, dtype=torch.uint8), torch.zeros(1, 1, dtype=torch.bool), policy.initial_state(1))
    with pytest.raises(ValueError, match="first must be"):
        policy(random_frames(1, 2), torch.zeros(1, 3, dtype=torch.bool), policy.initial_state(1))


def test_crafter_default_policy_from_factory():
    policy = make_policy(PolicyConfig(), gym.spaces.Discrete(17)).eval()
    assert set(policy.pi_head) == {"action"} and policy.img_shape == (64, 64, 3)
    frames = torch.randint(0, 256, (3, 5, 64, 64, 3), dtype=torch.uint8)
    first = torch.zeros(3, 5, dtype=torch.bool)
    out, state = policy(frames, first, policy.initial_state(3))
    assert out.logp["action"].shape == (3, 5, 17) and out.value.shape == (3, 5)
    entropy = policy_api.entropy(out.logp)
    assert torch.all(entropy > math.log(17) - 0.01)   # fresh heads: near-uniform
    logp_s, _, _ = run_steps(policy, frames, first, policy.initial_state(3))
    assert max_diff(out.logp, logp_s) < 1e-5
    minerl = make_policy(None, gym.spaces.Dict({"buttons": gym.spaces.Discrete(8641),
                                               "camera": gym.spaces.Discrete(121)}))
    assert {k: h.num_actions for k, h in minerl.pi_head.items()} == {"buttons": 8641, "camera": 121}
    with pytest.raises(ValueError, match="no policy head"):
        make_policy(None, gym.spaces.Box(0, 1, (3,)))


def test_factory_trains_with_gradients():
    with torch.enable_grad():
        policy = make_policy(PolicyConfig(img_size=16, hidsize=32, heads=2, n_blocks=1, memory_len=8,
                                          impala_chans=[4, 8, 8], cnn_outsize=32), gym.spaces.Discrete(5)).train()
        frames = random_frames(2, 6)
        out, _ = policy(frames, torch.zeros(2, 6, dtype=torch.bool), policy.initial_state(2))
        (out.logp["action"][..., 0].sum() + out.value.sum()).backward()
        grads = {n: p.grad for n, p in policy.named_parameters() if p.requires_grad}
        assert all(g is not None for g in grads.values())
        assert policy.value_head.normalizer.running_mean.grad is None


def test_feed_forward_policy_acts_on_each_frame_alone_and_has_no_state():
    """policy.n_blocks=0: no transformer blocks, so step t's output is a function of frame t only (whatever the
    frames before it and the episode-start flags), the state is empty, and it ships as no arrays."""
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(n_blocks=0, hidsize=32, cnn_outsize=32), gym.spaces.Discrete(5)).eval()
    assert len(policy.net.recurrent_layer.blocks) == 0 and policy.net.memory_len == 0
    state = policy.initial_state(2)
    assert policy_api.flatten_state(state) == [] and policy.state_to_arrays(state) == []
    assert policy.state_from_arrays([]) == ()
    frames = torch.randint(0, 256, (2, 6, 64, 64, 3), dtype=torch.uint8)
    first = torch.zeros(2, 6, dtype=torch.bool)
    whole, end_state = policy(frames, first, state)
    assert end_state == ()
    edited, flags = frames.clone(), first.clone()
    edited[:, :3] = 255 - edited[:, :3]
    flags[:, 2] = True
    changed, _ = policy(edited, flags, state)
    assert (changed.logp["action"][:, :3] - whole.logp["action"][:, :3]).abs().max() > 1e-4   # it reads the frame
    torch.testing.assert_close(changed.logp["action"][:, 3:], whole.logp["action"][:, 3:], atol=1e-6, rtol=0)
    torch.testing.assert_close(changed.value[:, 3:], whole.value[:, 3:], atol=1e-6, rtol=0)
    PolicyConfig(n_blocks=0).validate()
    with pytest.raises(Exception, match="policy.n_blocks"):
        PolicyConfig(n_blocks=-1).validate()


def test_space_to_depth_feeds_each_pixel_block_to_the_first_conv_as_channels():
    """policy.space_to_depth=2: a 64×64×3 frame enters the ImpalaCNN as 32×32×12, channel (c, dy, dx) of block
    (y, x) being pixel (2y+dy, 2x+dx, c) — so moving one pixel inside a block changes only that block's input."""
    policy = make_policy(PolicyConfig(space_to_depth=2), gym.spaces.Discrete(17)).eval()
    cnn = policy.net.img_process.cnn
    assert policy.img_shape == (64, 64, 3)
    assert cnn.stacks[0].firstconv.layer.in_channels == 12
    seen = {}
    hook = cnn.stacks[0].firstconv.register_forward_pre_hook(lambda mod, args: seen.update(x=args[0]))
    frames = torch.randint(0, 256, (1, 1, 64, 64, 3), dtype=torch.uint8)
    policy(frames, torch.zeros(1, 1, dtype=torch.bool), policy.initial_state(1))
    hook.remove()
    x_nchw = seen["x"]
    assert x_nchw.shape == (1, 12, 32, 32)
    pixels = frames[0, 0].float() / 255.0
    for c, dy, dx, y, x in [(0, 0, 0, 0, 0), (2, 1, 0, 5, 7), (1, 1, 1, 31, 31), (2, 0, 1, 16, 3)]:
        assert x_nchw[0, c * 4 + dy * 2 + dx, y, x] == pixels[2 * y + dy, 2 * x + dx, c]
    # the full forward still equals step-by-step replay (the property the learner's ratio = 1 rests on)
    frames = torch.randint(0, 256, (2, 6, 64, 64, 3), dtype=torch.uint8)
    first = torch.zeros(2, 6, dtype=torch.bool)
    out, _ = policy(frames, first, policy.initial_state(2))
    logp_s, _, _ = run_steps(policy, frames, first, policy.initial_state(2))
    assert max_diff(out.logp, logp_s) < 1e-5
    with pytest.raises(ValueError, match="space_to_depth=3"):
        make_policy(PolicyConfig(space_to_depth=3), gym.spaces.Discrete(17))


def test_nature_encoder_policy_replays_a_sequence_as_it_stepped_and_reads_every_pixel():
    """policy.image_encoder=nature (SB3's CnnPolicy's encoder in the small policy): the batched forward over a
    sequence equals stepping it frame by frame, and a change to one corner's pixels changes the latent."""
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(image_encoder="nature", hidsize=32, heads=4, cnn_outsize=32, memory_len=4),
                         gym.spaces.Discrete(5)).eval()
    assert type(policy.net.img_process.cnn).__name__ == "NatureCNN"
    frames = torch.randint(0, 256, (2, 7, 64, 64, 3), dtype=torch.uint8)
    first = torch.zeros(2, 7, dtype=torch.bool)
    first[1, 3] = True
    with torch.no_grad():
        whole, _ = policy(frames, first, policy.initial_state(2))
        state, steps = policy.initial_state(2), []
        for t in range(7):
            out, state = policy(frames[:, t:t + 1], first[:, t:t + 1], state)
            steps.append(out.logp["action"])
        torch.testing.assert_close(whole.logp["action"], torch.cat(steps, 1), atol=1e-5, rtol=0)
        edited = frames.clone()
        edited[:, :, 60:, 60:] = 255 - edited[:, :, 60:, 60:]            # the bottom-right corner only
        latent, _ = policy.net(frames, first, policy.initial_state(2))
        changed, _ = policy.net(edited, first, policy.initial_state(2))
    assert (changed - latent).abs().max() > 1e-3
    with pytest.raises(Exception, match="image_encoder"):
        PolicyConfig(image_encoder="resnet").validate()


def test_hud_stream_reads_each_item_slot_of_the_bottom_rows_on_its_own_and_replays_as_it_stepped():
    """policy.hud_rows=15: Crafter's inventory band (the bottom 15 of 64 rows) also goes through the HUD stream, one
    feature vector per item slot (2 × 9), beside the ImpalaCNN. A pixel changed in one slot changes that slot's
    features only; a change above the band none of them; the batched forward equals stepping; bad sizes fail."""
    from common.config import ConfigError
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(hud_rows=15, hud_channels=4, hidsize=32, heads=4, cnn_outsize=32,
                                      memory_len=4), gym.spaces.Discrete(17)).eval()
    process = policy.net.img_process
    assert process.linear.layer.in_features == 32 + 4 * 2 * 9
    plain = make_policy(PolicyConfig(hidsize=32, heads=4, cnn_outsize=32, memory_len=4), gym.spaces.Discrete(17))
    assert plain.net.img_process.hud is None and plain.net.img_process.linear.layer.in_features == 32
    frames = torch.randint(0, 256, (2, 5, 64, 64, 3), dtype=torch.uint8)

    def slot_features(x_bthwc):
        band = x_bthwc[:, :, -15:].reshape(-1, 15, 64, 3).permute(0, 3, 1, 2).float() / 255.0
        return process.hud(band)                                      # [N, 4, 2, 9]

    base = slot_features(frames)
    edited = frames.clone()
    edited[:, :, 64 - 3, 40] = 255 - edited[:, :, 64 - 3, 40]         # lower row of the band, column 40 of 64
    moved = (slot_features(edited) - base).abs().amax(dim=(0, 1))     # [2, 9]
    assert moved[1, 40 * 9 // 64] > 0
    moved[1, 40 * 9 // 64] = 0
    moved[1, max(0, 40 * 9 // 64 - 1):40 * 9 // 64 + 2] = 0           # a 3×3 conv pair reaches a neighbour slot's edge
    assert moved.max() == 0
    above = frames.clone()
    above[:, :, :49] = 255 - above[:, :, :49]
    assert torch.equal(slot_features(above), base)
    first = torch.zeros(2, 5, dtype=torch.bool)
    first[0, 2] = True
    out, _ = policy(frames, first, policy.initial_state(2))
    logp_s, _, _ = run_steps(policy, frames, first, policy.initial_state(2))
    assert max_diff(out.logp, logp_s) < 1e-5
    with pytest.raises(ConfigError, match="policy.hud_rows"):
        PolicyConfig(hud_rows=65).validate()
    with pytest.raises(ConfigError, match="policy.hud_channels"):
        PolicyConfig(hud_rows=15, hud_channels=0).validate()


def test_orthogonal_init_gives_sb3_gains_and_keeps_near_uniform_heads():
    from common.config import ConfigError
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(init="orthogonal"), gym.spaces.Discrete(17))
    layers = [m for m in policy.net.modules() if isinstance(m, (torch.nn.Linear, torch.nn.Conv2d))]
    assert layers
    for layer in layers:
        w = layer.weight.detach().flatten(1)
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w     # orthogonal rows (or columns) of norm √2
        assert torch.allclose(gram, 2.0 * torch.eye(len(gram)), atol=1e-4), layer
        assert layer.bias is None or not layer.bias.detach().any()
    value_w = policy.value_head.linear.weight.detach()
    assert torch.allclose((value_w ** 2).sum(), torch.tensor(1.0), atol=1e-5)   # one row of norm 1
    head_w = policy.pi_head["action"].linear_layer.weight.detach()
    assert torch.allclose(head_w.norm(dim=1), torch.full((17,), 0.01), atol=1e-6)
    default = make_policy(PolicyConfig(), gym.spaces.Discrete(17))
    assert not torch.allclose(default.net.lastlayer.layer.weight.detach().flatten(1).pow(2).sum(1), torch.tensor(2.0))
    with pytest.raises(ConfigError, match="policy.init"):
        PolicyConfig(init="xavier").validate()
