"""The VPT policy (OpenAI's MinecraftAgentPolicy), state_dict-compatible, following common.models.policy_api.

    from common.models.vpt import load_vpt
    policy = load_vpt("foundation-model-1x.model", "foundation-model-1x.weights")   # eval, fp32, CPU
    state = policy.initial_state(batch_size)
    out, state = policy(frames_bthwc_uint8, first_bt_bool, state)
    out.logp["buttons"]  # [B,T,8641]   out.logp["camera"]  # [B,T,121]   out.value  # [B,T] denormalised

Forward (vpt-notes §1.2): x/255 -> ImpalaCNN -> linear -> recurrent transformer blocks -> ReLU ->
lastlayer -> final_ln -> {categorical heads / temperature, value head (EWMA-denormalised)}.
The same class, sized small and with one categorical head "action", is the default Crafter policy
(see common.models.factory).
"""
from __future__ import annotations

import copy
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from common.models import policy_api
from common.models.policy_api import PolicyOutput
from common.models.vpt_attention import ResidualRecurrentBlocks
from common.models.vpt_files import ModelFileError, ModelSpec, read_model_file, read_weights
from common.models.vpt_heads import CategoricalActionHead, DictActionHead, ScaledMSEHead
from common.models.vpt_layers import FanInInitReLULayer, ImgObsProcess

MINERL_HEADS = {"buttons": 8641, "camera": 121}

# OpenAI MinecraftPolicy defaults, overridden by a .model file's net args.
DEFAULT_POLICY_KWARGS = dict(
    recurrence_type="transformer", impala_width=1, impala_chans=(16, 32, 32), hidsize=512,
    img_shape=(128, 128, 3), init_norm_kwargs={}, impala_kwargs={}, first_conv_norm=False,
    attention_mask_style="clipped_causal", attention_heads=8, attention_memory_size=2048,
    use_pointwise_layer=True, pointwise_ratio=4, pointwise_use_activation=False, n_recurrence_layers=1,
    recurrence_is_residual=True, timesteps=None, use_pre_lstm_ln=True, scale_input_img=True,
    img_statistics=None, diff_mlp_embedding=False, cnn_outsize=256,
    impala_nblock=2,  # residual blocks per ImpalaCNN stack (OpenAI: always 2; small Crafter policies may use 1)
    space_to_depth=1,  # f×f pixel blocks to channels before the ImpalaCNN (OpenAI: 1; the Crafter default: 2)
    image_encoder="impala",  # impala (OpenAI) | nature (NatureCNN, SB3's CnnPolicy's; small policies only)
    hud_rows=0, hud_channels=4, hud_cells=(2, 9),  # the HUD stream beside the encoder (OpenAI: none; vpt_layers)
)

# The three released foundation sizes (vpt-notes §1.1); the 2x kwargs are agent.py's POLICY_KWARGS.
FOUNDATION_KWARGS = dict(
    attention_heads=8, attention_mask_style="clipped_causal", attention_memory_size=256,
    diff_mlp_embedding=False, hidsize=1024, img_shape=[128, 128, 3], impala_chans=[16, 32, 32],
    impala_kwargs={"post_pool_groups": 1}, impala_width=4,
    init_norm_kwargs={"batch_norm": False, "group_norm_groups": 1}, n_recurrence_layers=4,
    only_img_input=True, pointwise_ratio=4, pointwise_use_activation=False, recurrence_is_residual=True,
    recurrence_type="transformer", timesteps=128, use_pointwise_layer=True, use_pre_lstm_ln=False)
FOUNDATION_SIZES = {"1x": dict(hidsize=1024, impala_width=4, attention_heads=8),
                    "2x": dict(hidsize=2048, impala_width=8, attention_heads=16),
                    "3x": dict(hidsize=3072, impala_width=12, attention_heads=24)}


def foundation_kwargs(size: str) -> dict:
    """MinecraftPolicy kwargs of the 1x / 2x / 3x foundation model."""
    return {**copy.deepcopy(FOUNDATION_KWARGS), **FOUNDATION_SIZES[size]}


def _check_supported(kw: dict) -> None:
    unsupported = {
        "recurrence_type": ("transformer",), "attention_mask_style": ("clipped_causal",),
        "recurrence_is_residual": (True,), "use_pointwise_layer": (True,), "img_statistics": (None,),
        "diff_mlp_embedding": (False,), "scale_input_img": (True,),
    }
    for key, allowed in unsupported.items():
        if kw[key] not in allowed:
            raise ModelFileError(f"VPT policy option {key}={kw[key]!r} is not supported (supported: {allowed})")
    if kw["timesteps"] is None:
        raise ModelFileError("VPT policy option timesteps is required (memory = attention_memory_size - timesteps)")


class VPTNet(nn.Module):
    """OpenAI's MinecraftPolicy: frames -> latent (B,T,hidsize)."""

    def __init__(self, **policy_kwargs):
        super().__init__()
        kw = {**DEFAULT_POLICY_KWARGS, **policy_kwargs}
        _check_supported(kw)
        self.hidsize = hid = int(kw["hidsize"])
        self.img_shape = tuple(int(s) for s in kw["img_shape"])
        chans = tuple(int(kw["impala_width"] * c) for c in kw["impala_chans"])
        init_norm = dict(kw["init_norm_kwargs"])
        dense_norm = dict(init_norm)  # dense layers: group/batch norm replaced by layer norm (policy.py)
        if dense_norm.pop("group_norm_groups", None) is not None:
            dense_norm["layer_norm"] = True
        if dense_norm.pop("batch_norm", False):
            dense_norm["layer_norm"] = True
        self.img_process = ImgObsProcess(
            cnn_outsize=int(kw["cnn_outsize"]), output_size=hid, dense_init_norm_kwargs=dense_norm,
            img_shape=self.img_shape, chans=chans, nblock=int(kw["impala_nblock"]), init_norm_kwargs=init_norm,
            first_conv_norm=bool(kw["first_conv_norm"]), space_to_depth=int(kw["space_to_depth"]),
            encoder=str(kw["image_encoder"]), hud_rows=int(kw["hud_rows"]), hud_channels=int(kw["hud_channels"]),
            hud_cells=tuple(int(c) for c in kw["hud_cells"]), **dict(kw["impala_kwargs"]))
        self.pre_lstm_ln = nn.LayerNorm(hid) if kw["use_pre_lstm_ln"] else None
        self.recurrent_layer = ResidualRecurrentBlocks(
            n_block=int(kw["n_recurrence_layers"]), hidsize=hid, heads=int(kw["attention_heads"]),
            memory_size=int(kw["attention_memory_size"]), timesteps=int(kw["timesteps"]),
            pointwise_ratio=int(kw["pointwise_ratio"]), pointwise_use_activation=bool(kw["pointwise_use_activation"]))
        self.lastlayer = FanInInitReLULayer(hid, hid, layer_type="linear", **dense_norm)
        self.final_ln = nn.LayerNorm(hid)

    @property
    def memory_len(self) -> int:
        """Frames each step attends to (0 without recurrent blocks: each step sees its own frame only)."""
        blocks = self.recurrent_layer.blocks
        return blocks[0].r.maxlen if len(blocks) else 0

    def forward(self, frames_bthwc: torch.Tensor, first_bt: torch.Tensor, state):
        x = self.img_process(frames_bthwc)   # uint8 frames: the ImpalaCNN scales them to [0, 1]
        if self.pre_lstm_ln is not None:
            x = self.pre_lstm_ln(x)
        x, state = self.recurrent_layer(x, first_bt, state)
        x = self.final_ln(self.lastlayer(F.relu(x)))
        return x, state


class VPTPolicy(nn.Module):
    """OpenAI's MinecraftAgentPolicy (``net``, ``value_head``, ``pi_head``) with the HPPG policy interface."""

    def __init__(self, policy_kwargs: dict, action_heads: dict[str, int] | None = None, temperature: float = 1.0):
        super().__init__()
        self.policy_kwargs = copy.deepcopy(policy_kwargs)
        self.action_heads = dict(action_heads or MINERL_HEADS)
        self.net = VPTNet(**policy_kwargs)
        hid = self.net.hidsize
        self.value_head = ScaledMSEHead(hid)
        self.pi_head = DictActionHead({name: CategoricalActionHead(hid, n, temperature)
                                       for name, n in self.action_heads.items()})

    # ------------------------------------------------------------------ temperature
    @property
    def temperature(self) -> float:
        return next(iter(self.pi_head.values())).temperature

    @temperature.setter
    def temperature(self, value: float) -> None:
        if not value > 0:
            raise ValueError(f"temperature must be > 0, got {value}")
        for head in self.pi_head.values():
            head.temperature = float(value)

    # ------------------------------------------------------------------ policy_api
    @property
    def img_shape(self) -> tuple[int, int, int]:
        return self.net.img_shape

    def initial_state(self, batch_size: int):
        """Per block (valid bool[B,128], K [B,heads,128,hid/heads], V likewise); nothing valid yet."""
        return self.net.recurrent_layer.initial_state(batch_size, device=self.value_head.linear.weight.device)

    def forward(self, frames_bthwc: torch.Tensor, first_bt: torch.Tensor, state):
        frames_bthwc, first_bt = torch.as_tensor(frames_bthwc), torch.as_tensor(first_bt)
        if (frames_bthwc.ndim != 5 or tuple(frames_bthwc.shape[2:4]) != self.img_shape[:2]
                or frames_bthwc.shape[-1] < self.img_shape[2]):
            raise ValueError(f"frames must be [B,T,{','.join(map(str, self.img_shape))}], "
                             f"got {tuple(frames_bthwc.shape)}")
        # channels beyond the image's (env.event_memory's, for the reward net) are not the policy's to read
        frames_bthwc = frames_bthwc[..., :self.img_shape[2]]
        if tuple(first_bt.shape) != tuple(frames_bthwc.shape[:2]):
            raise ValueError(f"first must be [B,T]={tuple(frames_bthwc.shape[:2])}, got {tuple(first_bt.shape)}")
        latent_bte, state = self.net(frames_bthwc, first_bt.to(torch.bool), state)
        v_normalized = self.value_head(latent_bte)
        out = PolicyOutput(logp=self.pi_head(latent_bte), value=self.value_head.denormalize(v_normalized),
                           value_normalized=v_normalized)
        return out, state

    def state_to_arrays(self, state):
        return policy_api.state_to_arrays(state)

    def state_from_arrays(self, arrays):
        return policy_api.state_from_arrays(self.initial_state(1), arrays)

    def spec(self) -> ModelSpec:
        """The .model description of this policy (for write_model_file)."""
        return ModelSpec(copy.deepcopy(self.policy_kwargs), {"temperature": self.temperature},
                         dict(self.action_heads))


def load_state_dict_checked(policy: VPTPolicy, state: dict[str, torch.Tensor], source: str = "weights") -> None:
    """``load_state_dict(strict=True)``, except that a file without ``value_head.*`` keeps a fresh value head
    (OpenAI loads with strict=False; a BC-only file may lack it).  Shape mismatches name the key."""
    own = policy.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if unexpected or any(not k.startswith("value_head.") for k in missing):
        raise ModelFileError(f"{source} does not match the model: missing {missing[:8]}, "
                             f"unexpected {unexpected[:8]} (check the .model file / size)")
    for k, v in state.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise ModelFileError(f"{source}: {k} has shape {tuple(v.shape)}, the model expects {tuple(own[k].shape)}")
    if missing:
        state = {**{k: own[k] for k in missing}, **state}
    policy.load_state_dict(state, strict=True)


def build_vpt(spec: ModelSpec, temperature: float | None = None) -> VPTPolicy:
    t = temperature if temperature is not None else spec.pi_head_kwargs.get("temperature", 1.0)
    return VPTPolicy(spec.policy_kwargs, spec.action_heads, float(t))


def load_vpt(model_file: str | Path, weights_file: str | Path | None = None, *,
             temperature: float | None = None) -> VPTPolicy:
    """Build the policy a .model file describes and load a .weights (or .safetensors) file into it.

    ``temperature`` overrides the .model file's ``pi_head_opts.temperature`` (1 when absent).
    Returns the policy in eval mode, float32, on the CPU.
    """
    spec = read_model_file(model_file)
    policy = build_vpt(spec, temperature)
    if weights_file is not None:
        load_state_dict_checked(policy, read_weights(weights_file), source=str(weights_file))
    return policy.float().eval()
