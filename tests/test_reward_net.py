"""Reward networks: the thesis' layers exactly (§3.3.3 / vpt-notes §3.4), the small default, eval mode."""
import numpy as np
import pytest
import torch
from torch import nn

from common.models.reward_net import SmallRewardNet, ThesisRewardNet, build_reward_net


def frames(n, side, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8))


def test_thesis_net_layers_match_the_thesis():
    net = ThesisRewardNet()
    convs = [m for m in net.feature_extractor if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == \
        [(3, 16, 7, 3), (16, 16, 5, 2), (16, 16, 3, 1), (16, 16, 3, 1)]
    kinds = [type(m).__name__ for m in net.feature_extractor]
    assert kinds == ["Conv2d", "BatchNorm2d", "Dropout2d", "ReLU"] * 4
    assert all(m.p == 0.5 for m in net.feature_extractor if isinstance(m, nn.Dropout2d))
    lin = [m for m in net.classifier if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin] == [(16 * 36 * 36, 64), (64, 1)]  # 256->84->40->38->36
    n_params = sum(p.numel() for p in net.parameters())
    assert 1.3e6 < n_params < 1.4e6   # "about 1.34 M params"


def test_thesis_net_eval_mode_is_deterministic_and_train_mode_is_not():
    net = ThesisRewardNet()
    x = frames(4, 64)                 # resized to 256×256 inside
    net.train()
    net(x)                            # BN statistics move off their init
    a, b = net(x), net(x)
    assert a.shape == (4,) and not torch.allclose(a, b)  # Dropout2d(0.5): the thesis' stochastic rewards
    net.eval()
    with torch.no_grad():
        c, d = net(x), net(x)
        single = net(x[:1])
    assert torch.equal(c, d)
    assert torch.allclose(single, c[:1], atol=1e-5)     # in eval mode a frame's reward ignores its batch


def test_small_net_shapes_and_batch_independence():
    net = SmallRewardNet(input_hw=64).eval()
    x = frames(5, 64, seed=1)
    with torch.no_grad():
        out = net(x)
        assert out.shape == (5,) and out.dtype == torch.float32
        assert torch.allclose(net(x[2:3]), out[2:3], atol=1e-5)
        assert net(frames(2, 32)).shape == (2,)        # other sizes are resized to input_hw


def test_build_reward_net_by_name_and_bad_names():
    assert isinstance(build_reward_net("small", input_hw=16, channels=[4, 8]), SmallRewardNet)
    assert isinstance(build_reward_net("thesis"), ThesisRewardNet)
    with pytest.raises(ValueError, match="unknown reward network 'resnet'"):
        build_reward_net("resnet")
    with pytest.raises(ValueError, match="bad arguments"):
        build_reward_net("small", widht=3)


def test_bad_frames_rejected():
    with pytest.raises(ValueError, match=r"\[N,H,W,3\]"):
        SmallRewardNet(input_hw=16)(torch.zeros(2, 3, 16, 16, dtype=torch.uint8))


def test_small_net_strides_keep_a_first_layer_at_full_resolution_and_bad_strides_are_refused():
    from common.models.reward_net import SmallRewardNet
    torch.manual_seed(0)   # the one pixel must survive a random initialisation's ReLUs
    full = SmallRewardNet(input_hw=16, channels=[4, 8, 8], strides=[1, 2, 2], in_channels=6).eval()
    assert full(torch.zeros(3, 16, 16, 6, dtype=torch.uint8)).shape == (3,)
    assert full.head[1].in_features == 8 * 4 * 4           # 16 -> 16 -> 8 -> 4
    assert SmallRewardNet(input_hw=16, channels=[4, 8, 8]).head[1].in_features == 8 * 2 * 2   # all stride 2
    frame = torch.zeros(1, 16, 16, 6, dtype=torch.uint8)
    dotted = frame.clone()
    dotted[0, 5, 5] = 255                                   # one pixel: it reaches the reward
    assert full(frame).item() != full(dotted).item()
    for bad in ([1, 2], [1, 3, 2]):
        with pytest.raises(ValueError, match="strides"):
            SmallRewardNet(channels=[4, 8, 8], strides=bad)


def test_hud_stream_sees_the_bottom_rows_per_cell_and_bad_settings_are_refused():
    from common.models.reward_net import SmallRewardNet
    torch.manual_seed(0)
    net = SmallRewardNet(input_hw=16, channels=[4, 8], hud_rows=4, hud_cells=[1, 4], hud_channels=3).eval()
    assert net.head[1].in_features == 8 * 4 * 4 + 3 * 1 * 4      # trunk 16 -> 8 -> 4, plus 3 features per cell
    frame = torch.zeros(2, 16, 16, 3, dtype=torch.uint8)
    hud_in = frame.clone()
    hud_in[:, 13, 9] = 255                                          # one pixel of the HUD band (rows 12..15)
    assert net(frame)[0].item() != net(hud_in)[0].item()
    with torch.no_grad():                                           # the HUD stream's cell of that pixel changes
        cells = net.hud(hud_in.permute(0, 3, 1, 2).float()[:, :, -4:] / 255 - 0.5) - \
            net.hud(frame.permute(0, 3, 1, 2).float()[:, :, -4:] / 255 - 0.5)
    assert cells[0, :, 0, 2].abs().sum() > 0 and cells[0, :, 0, 0].abs().sum() == 0
    for bad in (dict(hud_rows=17), dict(hud_rows=4, hud_cells=[0, 4]), dict(hud_rows=4, hud_cells=[4])):
        with pytest.raises(ValueError, match="hud_rows"):
            SmallRewardNet(input_hw=16, channels=[4, 8], **bad)


def test_hud_only_net_reads_nothing_above_the_hud_band():
    from common.models.reward_net import SmallRewardNet
    torch.manual_seed(0)
    net = SmallRewardNet(input_hw=16, channels=[], hud_rows=4, hud_cells=[1, 4], hud_channels=3).eval()
    assert net.features is None and net.head[1].in_features == 3 * 1 * 4
    frame = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
    world_moved, hud_moved = frame.clone(), frame.clone()
    world_moved[:, :12] = 255 - world_moved[:, :12]                 # everything above the band changes
    hud_moved[:, 13, 9] = 255 - hud_moved[:, 13, 9]
    assert torch.equal(net(frame), net(world_moved))
    assert not torch.equal(net(frame), net(hud_moved))
    with pytest.raises(ValueError, match="needs hud_rows"):
        SmallRewardNet(input_hw=16, channels=[])


def test_still_zero_pays_nothing_for_a_step_that_changes_nothing_also_in_training():
    from common.models.reward_net import SmallRewardNet
    torch.manual_seed(0)
    net = SmallRewardNet(input_hw=16, channels=[4, 8], in_channels=6, hud_rows=4, hud_cells=[1, 4],
                         hud_channels=3, dropout=0.5, still_zero=True).train()
    before = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8)
    after = before.clone()
    after[:, 13, 9] = 255 - after[:, 13, 9]
    still_r = net(torch.cat([before, before], -1))                   # dropout on: 0 up to float rounding
    assert still_r.abs().max() < 1e-6
    moved = net.eval()(torch.cat([before, after], -1))
    assert moved.abs().min() > 0
    with torch.no_grad():   # r̂ = w · (h(o_t, o_{t+1}) − h(o_t, o_t)): the plain head's output less its still twin's
        x = torch.cat([before, after], -1).permute(0, 3, 1, 2).float() / 255 - 0.5
        still = torch.cat([x[:, :3], x[:, :3]], 1)
        expected = (net.head[3:](net._hidden(x)) - net.head[3:](net._hidden(still))).view(-1)
    assert torch.allclose(moved, expected, atol=1e-6)
    with pytest.raises(ValueError, match="still_zero needs"):
        SmallRewardNet(input_hw=16, still_zero=True)


def test_inventory_net_reads_crafters_inventory_band_and_pays_a_still_step_nothing():
    from common.models.reward_net import build_reward_net
    net = build_reward_net("inventory", in_channels=6).eval()          # what the transition form builds
    assert net.hud_rows == 15 and net.features is None and net.still_zero      # 64 − 7·7 rows below the view
    torch.manual_seed(0)
    before = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    world_moved, item_gained = before.clone(), before.clone()
    world_moved[:, :49] = 255 - world_moved[:, :49]                # the local view changes, the inventory does not
    item_gained[:, 52:55, 30:33] = 255                             # an icon appears in the inventory
    with torch.no_grad():
        assert net(torch.cat([before, world_moved], -1)).abs().max() < 1e-6
        assert net(torch.cat([before, item_gained], -1)).abs().min() > 0
    assert build_reward_net("inventory", input_hw=128).hud_rows == 128 - 7 * 14


def test_inventory_ensemble_runs_only_the_steps_whose_band_changed_and_gives_what_running_all_gives():
    """The inventory net in the transition form (still_zero, the HUD band alone): a pair with equal bands pays
    exactly 0 and adds no gradient, so the ensemble runs only the changed pairs, on the band's rows alone;
    outputs and every parameter's gradient equal each member run on every whole pair (dropout off: one mask draw
    would differ in which rows it covers)."""
    from reward_service.ensemble import RewardEnsemble
    from reward_service.reward_form import net_input
    ensemble = RewardEnsemble("inventory", {"input_hw": 64, "dropout": 0.0}, 2, seed=0, form="transition").train()
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (7, 64, 64, 3), dtype=torch.uint8)
    frames[3] = frames[2]
    frames[3, 10, 10] = 255 - frames[3, 10, 10]            # 2 -> 3: the view changes, the band does not: pays 0
    frames[5, 49:] = frames[4, 49:]                         # 4 -> 5: nothing in the band changes
    lengths = [4, 3]                                        # 3 and 6 end their runs: paired with themselves
    ran = []
    hooks = [m.hud.register_forward_hook(lambda module, args, out: ran.append(tuple(args[0].shape)))
             for m in ensemble.members]
    rewards_mn = ensemble.member_rewards(frames, lengths)
    for hook in hooks:
        hook.remove()
    assert [n for n, *_ in ran] == [6, 6] and all(shape[2] == 15 for shape in ran)   # 0, 1, 5 beside their twins
    assert torch.equal(rewards_mn[:, [2, 3, 4, 6]], torch.zeros(2, 4)) and rewards_mn[:, [0, 1, 5]].abs().min() > 0
    pairs = net_input(frames, lengths, "transition")
    full_mn = torch.stack([member(pairs) for member in ensemble.members])   # whole frames, every pair
    assert torch.allclose(rewards_mn, full_mn, atol=1e-6)
    params = list(ensemble.parameters())
    grads = torch.autograd.grad(rewards_mn.square().sum() + rewards_mn.sum(), params, allow_unused=True)
    full_grads = torch.autograd.grad(full_mn.square().sum() + full_mn.sum(), params, allow_unused=True)
    for g, g_full in zip(grads, full_grads):
        assert (g is None and g_full is None) or torch.allclose(g, g_full, atol=1e-6)
    assert torch.equal(ensemble.member_rewards(frames[[0, 0, 0]], [3]), torch.zeros(2, 3))   # nothing changed
    big = torch.nn.functional.interpolate(frames.permute(0, 3, 1, 2).float(), scale_factor=2).round().to(
        torch.uint8).permute(0, 2, 3, 1)                    # 128² frames: resized to 64² first, every pair is run
    big[5, 100] = 255 - big[5, 100]                         # a change above the bottom 15 of 128 rows, in the band
    big_mn = ensemble.member_rewards(big, lengths)
    assert torch.allclose(big_mn, torch.stack([m(net_input(big, lengths, "transition")) for m in ensemble.members]),
                          atol=1e-6) and big_mn[:, 4].abs().min() > 0
    state_form = RewardEnsemble("inventory", {"input_hw": 64}, 2, seed=0, form="frame").eval()   # no still twin:
    assert torch.allclose(state_form.member_rewards(frames),                          # every frame, its band's rows
                          torch.stack([member(frames) for member in state_form.members]), atol=1e-6)


def test_inventory_arch_is_a_reward_arch_and_still_zero_only_where_both_frames_are_seen():
    from common.config import ConfigError, RewardConfig
    from common.models.reward_net import build_reward_net
    RewardConfig(arch="inventory", form="frame").validate()
    assert not build_reward_net("inventory").still_zero                   # frame form: one frame, a state reward
    with pytest.raises(ConfigError, match="small\\|inventory\\|thesis"):
        RewardConfig(arch="big").validate()


def test_inventory_net_refuses_a_whole_frame_setting_with_an_error_that_names_the_arch():
    from common.models.reward_net import build_reward_net
    with pytest.raises(ValueError, match="reward network 'inventory': bad arguments .*channels"):
        build_reward_net("inventory", channels=[16, 32])
    with pytest.raises(ValueError, match="still_zero needs"):
        build_reward_net("inventory", in_channels=5, still_zero=True)   # one frame with its memory: no pair
    assert build_reward_net("inventory", in_channels=10).still_zero     # a pair of frames with their memory


def test_view_saturation_sees_crafters_sleep_and_pays_a_wake_up_that_the_band_does_not_show():
    from common.config import EnvConfig
    from common.envs import make_env
    from common.models.reward_net import build_reward_net
    env = make_env(EnvConfig(event_memory="off"), seed=0)     # RGB frames: the net's pair is 6 channels
    awake, _ = env.reset(seed=0)
    player = env.unwrapped._env._player
    player.inventory["energy"] = 3                      # tired enough to sleep
    asleep = env.step(6)[0]                             # sleep: Crafter greys the view
    player.inventory["energy"] = 9
    woken, _, _, _, info = env.step(0)                  # full energy: the player wakes (an achievement)
    assert player.achievements["wake_up"] == 1
    net = build_reward_net("inventory", in_channels=6, view_saturation=True).eval()
    saturation = net._saturation(torch.from_numpy(np.stack([np.concatenate([asleep, woken], -1),
                                                            np.concatenate([awake, awake], -1)])))
    assert saturation[0, 0] < 0.2 and saturation[0, 1] > 0.5 and saturation[1, 0] > 0.5
    torch.manual_seed(0)
    grey = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    grey[:, :49] = grey[:, :49, :, :1]                  # a grey view above an unchanged band
    colour = grey.clone()
    colour[:, :49, :, 0] = 255 - colour[:, :49, :, 0]
    plain = build_reward_net("inventory", in_channels=6).eval()
    with torch.no_grad():
        assert plain(torch.cat([grey, colour], -1)).abs().max() < 1e-6      # the band alone: nothing happened
        assert net(torch.cat([grey, colour], -1)).abs().min() > 0           # the view's colour came back
        assert net(torch.cat([colour, colour], -1)).abs().max() < 1e-6      # still step: 0 as ever
    assert net.head[1].in_features == plain.head[1].in_features + 2       # o_t's and o_{t+1}'s
