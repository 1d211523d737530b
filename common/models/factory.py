"""``make_policy(policy_cfg, action_space)``: the one place actors, learner and BC get a policy from.

* ``arch = "vpt_small"`` (default): a small member of the VPT family for Crafter — same modules, sized by
  ``policy.{img_size, space_to_depth, impala_width, impala_chans, impala_blocks, cnn_outsize, hud_rows, hud_channels,
  hidsize, n_blocks, heads, memory_len}``,
  fresh init (heads scaled down so the initial policy is near uniform).
* ``arch = "vpt"``: sized by an OpenAI ``.model`` file (``policy.model_file``), optionally starting from
  ``policy.weights_file``.

Action heads follow the action space: ``Discrete(n)`` -> one head ``"action"``; a ``Dict`` of Discretes (the
MineRL agent space ``{buttons: Discrete(8641), camera: Discrete(121)}``) -> one head per key.
"""
from __future__ import annotations

import math

import gymnasium as gym
from torch import nn

from common.models.vpt import VPTPolicy, build_vpt, load_state_dict_checked
from common.models.vpt_files import read_model_file, read_weights
from common.models.vpt_heads import small_init_

HEAD_INIT_SCALE = 0.01  # fresh action heads: rows of norm 0.01 -> near-uniform initial policy


def action_heads_for(action_space) -> dict[str, int]:
    """{head name: number of actions} for a gymnasium action space."""
    if isinstance(action_space, gym.spaces.Discrete):
        return {"action": int(action_space.n)}
    if isinstance(action_space, gym.spaces.Dict) and all(
            isinstance(s, gym.spaces.Discrete) for s in action_space.spaces.values()):
        return {name: int(s.n) for name, s in action_space.spaces.items()}
    raise ValueError(f"no policy head for action space {action_space}: expected Discrete(n) or a Dict of "
                     f"Discrete spaces (the MineRL agent space buttons/camera)")


def small_policy_kwargs(cfg) -> dict:
    """MinecraftPolicy kwargs of the small (Crafter) member of the family, from a PolicyConfig."""
    memory_len = int(getattr(cfg, "memory_len", 128))
    return dict(
        recurrence_type="transformer", attention_mask_style="clipped_causal",
        img_shape=[int(getattr(cfg, "img_size", 64))] * 2 + [3],
        impala_width=int(getattr(cfg, "impala_width", 1)),
        impala_chans=list(getattr(cfg, "impala_chans", [8, 16, 16])),
        impala_kwargs={"post_pool_groups": 1}, impala_nblock=int(getattr(cfg, "impala_blocks", 2)),
        space_to_depth=int(getattr(cfg, "space_to_depth", 1)),
        image_encoder=str(getattr(cfg, "image_encoder", "impala")),
        hud_rows=int(getattr(cfg, "hud_rows", 0)), hud_channels=int(getattr(cfg, "hud_channels", 4)),
        init_norm_kwargs={"batch_norm": False, "group_norm_groups": 1},
        cnn_outsize=int(getattr(cfg, "cnn_outsize", 256)),
        hidsize=int(getattr(cfg, "hidsize", 256)),
        n_recurrence_layers=int(getattr(cfg, "n_blocks", 2)),
        attention_heads=int(getattr(cfg, "heads", 4)),
        attention_memory_size=2 * memory_len, timesteps=memory_len,  # memory = size - timesteps (VPT: 256-128)
        pointwise_ratio=4, pointwise_use_activation=False, recurrence_is_residual=True,
        use_pointwise_layer=True, use_pre_lstm_ln=False)


def orthogonal_init_(policy: VPTPolicy) -> None:
    """SB3 PPO's initialisation: orthogonal weights of gain √2 in every conv and linear layer, zero biases, and
    gain 1 for the value head (the action heads are then scaled down by the caller)."""
    for module in policy.modules():
        if isinstance(module, (nn.Linear, nn.Conv2d)):
            nn.init.orthogonal_(module.weight, gain=math.sqrt(2))
            if module.bias is not None:
                nn.init.zeros_(module.bias)
    nn.init.orthogonal_(policy.value_head.linear.weight, gain=1.0)


def make_policy(policy_cfg, action_space) -> VPTPolicy:
    """Build the policy for ``action_space`` as ``policy_cfg`` (a PolicyConfig, or None for defaults) says."""
    arch = getattr(policy_cfg, "arch", "vpt_small")
    temperature = float(getattr(policy_cfg, "temperature", 0.0) or 0.0) or None
    heads = action_heads_for(action_space)
    if arch == "vpt_small":
        policy = VPTPolicy(small_policy_kwargs(policy_cfg), heads, temperature or 1.0)
        if getattr(policy_cfg, "init", "vpt") == "orthogonal":
            orthogonal_init_(policy)
        for head in policy.pi_head.values():
            small_init_(head.linear_layer, HEAD_INIT_SCALE)
    elif arch == "vpt":
        model_file = getattr(policy_cfg, "model_file", "")
        if not model_file:
            raise ValueError("policy.arch=vpt needs policy.model_file (an OpenAI .model file)")
        spec = read_model_file(model_file)
        if spec.action_heads != heads:
            raise ValueError(f"{model_file} has action heads {spec.action_heads}, the env needs {heads}")
        policy = build_vpt(spec, temperature)
    else:
        raise ValueError(f"unknown policy.arch {arch!r} (expected vpt_small or vpt)")
    weights_file = getattr(policy_cfg, "weights_file", "")
    if weights_file:
        load_state_dict_checked(policy, read_weights(weights_file), source=weights_file)
    return policy.float()
