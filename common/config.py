"""The one config system: a dataclass per section, loaded from TOML, overridden by ``--set section.key=value``.

Every process parses its command line with :func:`build_arg_parser` + :func:`load_config`; the resolved
config is written to ``<run_dir>/config.<service>.toml`` by :func:`save_resolved`. Unknown settings and values
of the wrong type fail at start with a :class:`ConfigError` that names the setting.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from common.fsutil import atomic_write


PASSWORD_ENV = "HPPG_ZENOH_PASSWORD"   # the zenoh password, so it is neither on a command line nor in a file


class ConfigError(ValueError):
    """A setting is unknown or has a bad value; the message names the setting."""


@dataclass
class RunConfig:
    name: str = "hppg"            # run name: every Zenoh key lives under hppg/<name>/
    run_dir: str = "runs/latest"  # where metrics, checkpoints, databases and summary.json go
    seed: int = 0                 # base seed; each process derives its own from it


@dataclass
class TransportConfig:
    mode: str = "client"            # zenoh mode of service sessions: client | peer
    connect: list[str] = field(default_factory=list)   # router endpoints, e.g. ["tcp/10.0.0.5:7447"]
    listen: list[str] = field(default_factory=list)    # endpoints to listen on (router / peer mode)
    multicast_scouting: bool = False  # zenoh multicast discovery; off so runs never join strangers
    zenoh_config: str = ""          # a zenoh JSON5 file read first (TLS, mTLS, ACL: deploy/, docs/security.md)
    user: str = ""                  # zenoh user/password authentication (optional)
    password: str = ""              # prefer password_file or $HPPG_ZENOH_PASSWORD; never written to saved configs
    password_file: str = ""         # file holding the password (one line; keep it mode 0600)
    block_timeout_s: float = 60.0   # how long a BLOCK put may wait on a stalled receiver before the link closes
    stats_every_s: float = 2.0      # period of stats/<service>/<id> publications

    def validate(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ConfigError(f"transport.mode: expected client|peer|router, got {self.mode!r}")
        for ep in self.connect + self.listen:
            if "/" not in ep:
                raise ConfigError(f"transport endpoint {ep!r}: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447")
        if self.mode == "peer" and not self.listen:   # zenoh's own default is every interface (tcp/[::]:0)
            raise ConfigError("transport.mode=peer needs transport.listen (e.g. tcp/127.0.0.1:0): zenoh would "
                              "otherwise listen on every interface")
        if self.zenoh_config and not Path(self.zenoh_config).is_file():
            raise ConfigError(f"transport.zenoh_config: no such file {self.zenoh_config!r}")
        if self.password_file and not Path(self.password_file).is_file():
            raise ConfigError(f"transport.password_file: no such file {self.password_file!r}")
        if (self.password or self.password_file) and not self.user:
            raise ConfigError("transport.password / transport.password_file given without transport.user")

    def resolved_password(self) -> str:
        """The password: ``password_file``, else ``$HPPG_ZENOH_PASSWORD``, else ``password``."""
        if self.password_file:
            return Path(self.password_file).read_text().strip()
        return os.environ.get(PASSWORD_ENV) or self.password


@dataclass
class EnvConfig:
    spec: str = "crafter"   # crafter | minerl:<BASALT id> | any gymnasium id with pixel observations
    size: int = 64          # model-input frame side (crafter: 64)
    view_size: int = 256    # side of frames rendered for people (segments' viewing clips)
    max_episode_steps: int = 10000  # episode cap (crafter's own default)
    event_memory: str = "auto"  # on | off | auto (on for crafter): 2 more frame channels, where crafter's inventory
                                # band has brightened and darkened so far this episode (common/envs/event_memory.py),
                                # for the reward net; the policy reads the RGB channels only
    wake_memory: bool = False   # with event_memory: its bottom band row lights once the player first wakes up this
                                # episode (the view's grey turns to colour), the one paid event the band never shows;
                                # off: it did not raise the return over 5 seeds (docs/label-efficiency.md)
    stat_memory: bool = False   # with event_memory: a stat row too, read from crafter's digits: marks for the first
                                # meal and drink, and for a health point gained or lost in the step (a digit's rise
                                # and fall look alike to the nets)
    item_memory: bool = False   # with event_memory, instead of stat_memory: a mark per inventory item, lit from its
                                # count's first rise (collect, eat, drink, make) and first fall (place) this episode,
                                # and health's gain and loss marks (common/envs/event_memory.py)

    def validate(self) -> None:
        if self.size < 8 or self.view_size < 8:
            raise ConfigError("env.size / env.view_size must be >= 8")
        if self.event_memory not in ("on", "off", "auto"):
            raise ConfigError(f"env.event_memory: expected on|off|auto, got {self.event_memory!r}")
        if self.event_memory == "on" and self.spec != "crafter":
            raise ConfigError(f"env.event_memory: only crafter has an inventory band to remember, not {self.spec!r}")
        if self.stat_memory and self.item_memory:
            raise ConfigError("env.stat_memory and env.item_memory mark the same row: set one")
        for name in ("wake_memory", "stat_memory", "item_memory"):
            if getattr(self, name) and not self.remembers_events:
                raise ConfigError(f"env.{name}: marks rows of env.event_memory's channels, which are off here "
                                  f"(env.event_memory={self.event_memory}, env.spec={self.spec})")

    @property
    def remembers_events(self) -> bool:
        return self.spec == "crafter" and self.event_memory in ("on", "auto")

    @property
    def obs_channels(self) -> int:
        """Channels of the model-input frames: RGB, and the event memory's two where it is on."""
        return 3 + 2 * self.remembers_events


@dataclass
class PolicyConfig:
    arch: str = "vpt_small"     # policy family member: vpt_small (Crafter default) | vpt (sized by a .model file)
    model_file: str = ""        # OpenAI .model file (arch=vpt)
    weights_file: str = ""      # OpenAI .weights file to start from (BC or foundation); also the KL prior
    img_size: int = 64          # vpt_small: model-input frame side (match env.size)
    space_to_depth: int = 2     # vpt_small: f×f pixel blocks become channels before the ImpalaCNN (lossless; VPT: 1)
    image_encoder: str = "impala"  # vpt_small: impala (VPT's ImpalaCNN, sized below) | nature (SB3's CnnPolicy's
                                   # NatureCNN: 32,64,64 channels, cnn_outsize features; same CPU per frame here)
    impala_width: int = 1       # vpt_small: multiplier on impala_chans (VPT 1x uses 4)
    impala_chans: list[int] = field(default_factory=lambda: [8, 16, 16])  # vpt_small: ImpalaCNN stack widths (2.5× cheaper to train than 16,32,32 on a CPU)
    impala_blocks: int = 1      # vpt_small: residual blocks per ImpalaCNN stack (VPT: 2; each costs 2 convs)
    cnn_outsize: int = 128      # vpt_small: ImpalaCNN output features (VPT: 256)
    hud_rows: int = 0           # vpt_small: the frame's bottom rows also read at full resolution, one feature vector
                                # per item slot (Crafter's inventory band: 15 of 64 rows; 0 = off)
    hud_channels: int = 4       # vpt_small: channels of that HUD stream
    hidsize: int = 128          # vpt_small: transformer width (VPT 1x: 1024; 256 learned no more on Crafter)
    n_blocks: int = 1           # vpt_small: recurrent transformer blocks (VPT: 4; 0 = none: a feed-forward policy,
                                # each action from its own frame, no state)
    heads: int = 4              # vpt_small: attention heads (hidsize / heads = head dim)
    memory_len: int = 32        # vpt_small: frames each step attends to, itself included (VPT: 128)
    temperature: float = 0.0    # logits divisor at sampling and training; 0 = the .model file's (vpt_small: 1)
    init: str = "vpt"           # vpt_small's fresh weights: vpt (VPT's fan-in-normed layers) | orthogonal (SB3 PPO's:
                                # gain √2 for every conv and linear layer, 1 for the value head; action heads 0.01)

    def validate(self) -> None:
        if self.arch not in ("vpt_small", "vpt"):
            raise ConfigError(f"policy.arch: expected vpt_small|vpt, got {self.arch!r}")
        if self.init not in ("vpt", "orthogonal"):
            raise ConfigError(f"policy.init: expected vpt|orthogonal, got {self.init!r}")
        if self.image_encoder not in ("impala", "nature"):
            raise ConfigError(f"policy.image_encoder: expected impala|nature, got {self.image_encoder!r}")
        if self.arch == "vpt" and not self.model_file:
            raise ConfigError("policy.model_file is required with policy.arch=vpt")
        for name in ("img_size", "space_to_depth", "impala_width", "impala_blocks", "cnn_outsize", "hidsize", "heads", "memory_len"):
            if getattr(self, name) < 1:
                raise ConfigError(f"policy.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_blocks < 0:
            raise ConfigError(f"policy.n_blocks must be >= 0 (0 = a feed-forward policy), got {self.n_blocks}")
        if not 0 <= self.hud_rows <= self.img_size or self.hud_channels < 1:
            raise ConfigError(f"policy.hud_rows must be in 0..policy.img_size ({self.img_size}) and policy.hud_channels "
                              f">= 1, got {self.hud_rows} and {self.hud_channels}")
        if self.img_size % self.space_to_depth:
            raise ConfigError(f"policy.space_to_depth ({self.space_to_depth}) must divide policy.img_size "
                              f"({self.img_size})")
        if self.hidsize % self.heads:
            raise ConfigError(f"policy.hidsize ({self.hidsize}) must be divisible by policy.heads ({self.heads})")
        if self.temperature < 0:
            raise ConfigError(f"policy.temperature must be >= 0, got {self.temperature}")


@dataclass
class ActorConfig:
    num_actors: int = 2          # actor processes `launch.py all` starts (on 2 cores with the reward model in the
                                 # loop, 2 × 8 envs trains about 1.7× the env steps/s of 1 × 16; 1 × 16 costs
                                 # about 20 % less CPU per step: the choice where the run gets one core)
    envs_per_actor: int = 8      # environments stepped in lockstep by one actor (one batched policy call a step)
    env_workers: int = 0         # processes an actor's envs are shared among, stepping at once (0 = in the actor's
                                 # own process; at most one per env; Crafter is pure Python, so one process steps
                                 # its envs on one core)
    chunk_len: int = 64          # steps per trajectory chunk sent to the learner
    segment_len: int = 25        # steps per clip offered for labelling
    segment_every: int = 400     # mean steps between segment starts per env, at random gaps: the label budget
                                 # (2.5 clips per 1k env steps, ≤ 5 pairs with reuse: ~1000 labels per 200k steps)
    first_segments: int = -1     # the fleet's first N segments start first_segment_every steps apart per env
    first_segment_every: int = 100  # instead (each env's share: N / all envs, rounded up; never slower than
                                 # segment_every): -1 = the learner's reward warm-up's labels at LABELS_PER_SEGMENT
                                 # (167 for 250, where learner.reward = model, else none), 4 × sooner than
                                 # segment_every asks (docs/label-efficiency.md); 0 = off
    deterministic: bool = False  # argmax actions (evaluation)
    max_env_steps: int = 0       # stop after this many steps (0 = until told to stop)
    # flow control (actors/flow.py): an actor's share of each learner batch, in chunk rounds per policy version.
    # -1 = auto: ceil(learner.batch_chunks / (actors alive * envs_per_actor)); 0 = never wait
    max_chunks_per_version: int = -1
    chunks_ahead: int = 1        # batches an actor may run ahead of the learner: 1 = produce the next batch
                                 # while it trains (chunks trained at lag 1); 0 = wait (on-policy, actors idle)
    max_wait_for_weights_s: float = 120.0  # a waiting actor goes on anyway after this long (learner gone?)
    nice: int = 0                # raise the actor processes' niceness by this much (0-19): where the reward
                                 # service shares the cores, it then trains more per env step (the envs wait)

    def validate(self) -> None:
        if not 0 <= self.nice <= 19:
            raise ConfigError(f"actor.nice must be in 0..19, got {self.nice}")
        if self.first_segments < -1:
            raise ConfigError(f"actor.first_segments must be >= 0 or -1 (auto), got {self.first_segments}")
        for name in ("num_actors", "envs_per_actor", "chunk_len", "segment_len", "segment_every", "first_segment_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"actor.{name} must be >= 1, got {getattr(self, name)}")
        if self.chunks_ahead < 0:
            raise ConfigError(f"actor.chunks_ahead must be >= 0, got {self.chunks_ahead}")
        if self.env_workers < 0:
            raise ConfigError(f"actor.env_workers must be >= 0, got {self.env_workers}")


@dataclass
class LearnerConfig:
    max_env_steps: int = 0       # stop once this many env steps were trained on (0 = run until stopped)
    max_policy_lag: int = 4      # chunks older than this many policy versions are dropped and counted
    reward: str = "model"        # model (reward service) | env (true reward; baselines only) | env-sign: the sign of
                                 # the true reward (what a teacher's order of one-event clips conveys: Crafter's
                                 # achievement and a health point then weigh the same; docs/label-efficiency.md) |
                                 # survival: +1 every step (staying alive, nothing of the task: a baseline)
    reward_disagreement_coef: float = 0.0  # κ: r̂ = mean − κ·(std − its recent mean) of the members' z-scores: less where
                                           # the ensemble disagrees (against reward hacking; 0 = the plain mean)
    batch_chunks: int = 16       # chunks per policy-phase iteration (one new policy version each)
    minibatch_chunks: int = 2    # whole chunks per minibatch (never flattened steps); with E_π = 2, 16 policy steps
                                 # per batch, as SB3 PPO's 4 epochs of 4 (docs/architecture.md "Presets")
    lr: float = 3e-4             # policy Adam lr (from scratch; fine-tuning VPT: 2e-5, deploy/vpt-finetune.toml;
                                 # 1e-3 learned faster early but its entropy fell sooner, docs/crafter-tuning.md)
    critic_lr: float = 3e-4      # disjoint critic's Adam lr
    lr_schedule: str = "auto"    # constant | linear: all three lrs fall linearly to 0 at learner.max_env_steps, over
                                 # the steps trained (from the reward warm-up's end on) | auto: linear where
                                 # max_env_steps is set, else constant (docs/architecture.md "Presets")
    # the disjoint critic's size: policy.* settings (JSON) that differ from the policy's; "{}" = the same model.
    # Predicting the value needs less width than acting (vpt_small only; arch=vpt's critic is the .model's).
    critic_policy: str = '{"heads": 2, "impala_chans": [4, 8, 8]}'
    aux_lr: float = 3e-4         # aux-phase Adam lr (its own optimiser, as official PPG)
    weight_decay: float = 0.0    # Adam weight decay (VPT RL used 0.04)
    adam_eps: float = 1e-8       # Adam ε of all three optimisers (PyTorch's default; SB3 PPO uses 1e-5)
    gamma: float = 0.99          # discount γ (table 3.2)
    gae_lambda: float = 0.95     # GAE λ (table 3.2)
    clip_eps: float = 0.2        # PPO ratio clip ε (table 3.2)
    clip_centre: str = "proximal"  # π_old of the ratio: proximal = the policy as the policy phase starts, with
                                 # π_old/π_behaviour weights (decoupled PPO; actors run ahead) | behaviour (thesis)
    value_clip_eps: float = 0.2  # value clip ε around V_old (table 3.2); 0 = unclipped
    entropy_coef: float = 0.01   # β_s entropy bonus (table 3.2)
    kl_prior_coef: float = 0.0   # λ of λ·KL(π_prior ‖ π) (VPT fine-tuning: 0.2; 0 = no prior, from scratch)
    kl_prior_decay: float = 0.9995  # λ multiplied by this after every iteration (VPT: 0.9995)
    policy_value_coef: float = 0.0  # c of c·L_aux (eq. 2.4) added to every policy-phase step: the policy's value
                                    # head trained with its features as PPO's shared loss does (0 = PPG: aux phase only)
    beta_clone: float = 1.0      # β_clone of the aux phase's KL(π_before_aux ‖ π) (PPG: 1)
    policy_epochs: int = 2       # E_π (table 3.2 and official PPG: 1, deploy/vpt-finetune.toml; on Crafter 2 learned
                                 # more per CPU-second: docs/crafter-tuning.md)
    value_epochs: int = 1        # E_V
    aux_epochs: int = 1          # E_aux (table 3.2: 5; an aux phase costs E_aux × (policy + critic) passes per batch)
    aux_every: int = 4           # N_π: policy iterations per aux phase (table 3.2 "wake cycles pr. auxiliary": 2)
    aux_fraction: float = 0.25   # share of B's chunks (drawn at random, whole minibatches) an aux phase trains on
                                 # (Crafter: a quarter, so the aux phase costs a quarter of a policy phase per batch)
    max_grad_norm: float = 5.0   # gradient-norm clip (table 3.2)
    normalize_advantages: bool = True  # advantages to mean 0 / std 1 over each batch
    normalize_advantages_per_minibatch: bool = False  # ... over each minibatch instead (SB3 PPO's scope)
    normalize_rewards: bool = True     # divide rewards by the running std of discounted returns (official PPG)
    wait_for_labels: int = 0     # seed mode: block before each aux phase until this many new labels (0 = never)
    reward_warmup_labels: int = 250  # reward=model: the policy stays as initialised until the reward model in use
                                 # has seen this many labels; its batches count as env steps and are not trained
                                 # on, actors roll out on, so clips reach the labellers (0 = off;
                                 # docs/label-efficiency.md: the weak first models cost most)
    reward_warmup_max_share: float = 0.5  # ... and at the latest once this share of learner.max_env_steps is done
                                 # (when set), so a short run trains too
    checkpoint_every: int = 50   # iterations between checkpoints (also on SIGTERM)
    checkpoint_every_s: float = 60.0  # ... and at the first iteration this many seconds after the last (0 = off)
    keep_checkpoints: int = 3    # newest checkpoints kept
    device: str = "cpu"          # torch device of the learner
    threads: int = 0             # torch CPU threads (0 = half the cores, at least 1: services share the CPU)
    max_pending_chunks: int = 0  # chunks buffered for training, freshest kept (0 = 4 × batch_chunks)
    log_every: int = 1           # iterations between metric lines
    world_size: int = 1          # data-parallel ranks on all hosts together (learner/data_parallel.py; also --world-size)
    first_rank: int = 0          # lowest rank this host runs; rank 0 is the learner service (Zenoh), others train only
    ranks_here: int = 0          # ranks this host starts (0 = world_size - first_rank)
    dist_address: str = ""       # host:port of rank 0's rendezvous ("" = 127.0.0.1 and a free port: one host only)
    dist_backend: str = "auto"   # auto (nccl on cuda, gloo on cpu) | gloo | nccl
    publish_dtype: str = "float32"  # policy weights sent to actors as float32 | bfloat16 (half the bytes; actors
                                    # act with the rounded weights, the PPO ratio corrects for it)

    def validate(self) -> None:
        self._validate_ranks()
        if self.publish_dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"learner.publish_dtype: expected float32|bfloat16, got {self.publish_dtype!r}")
        if self.reward not in ("model", "env", "env-sign", "survival"):
            raise ConfigError(f"learner.reward: expected model|env|env-sign|survival, got {self.reward!r}")
        if not 0.0 < self.aux_fraction <= 1.0:
            raise ConfigError(f"learner.aux_fraction must be in (0, 1], got {self.aux_fraction}")
        if self.lr_schedule not in ("auto", "constant", "linear"):
            raise ConfigError(f"learner.lr_schedule: expected auto|constant|linear, got {self.lr_schedule!r}")
        if self.lr_schedule == "linear" and not self.max_env_steps:
            raise ConfigError("learner.lr_schedule=linear needs learner.max_env_steps (or --max-env-steps): the lr "
                              "falls to 0 there")
        if self.clip_centre not in ("proximal", "behaviour"):
            raise ConfigError(f"learner.clip_centre: expected proximal|behaviour, got {self.clip_centre!r}")
        for name in ("batch_chunks", "minibatch_chunks", "policy_epochs", "aux_every", "checkpoint_every",
                     "keep_checkpoints", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"learner.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("value_epochs", "aux_epochs", "wait_for_labels", "reward_warmup_labels", "max_policy_lag",
                     "max_env_steps",
                     "checkpoint_every_s", "reward_disagreement_coef", "policy_value_coef"):
            if getattr(self, name) < 0:
                raise ConfigError(f"learner.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ConfigError("learner.gamma and learner.gae_lambda must be in [0, 1]")
        if not self.adam_eps > 0:
            raise ConfigError(f"learner.adam_eps must be > 0, got {self.adam_eps}")
        if not 0.0 <= self.reward_warmup_max_share <= 1.0:
            raise ConfigError(f"learner.reward_warmup_max_share must be in [0, 1], got {self.reward_warmup_max_share}")

    def _validate_ranks(self) -> None:
        if self.world_size < 1:
            raise ConfigError(f"learner.world_size must be >= 1, got {self.world_size}")
        if self.dist_backend not in ("auto", "gloo", "nccl"):
            raise ConfigError(f"learner.dist_backend: expected auto|gloo|nccl, got {self.dist_backend!r}")
        if not 0 <= self.first_rank < self.world_size or self.ranks_here < 0 or \
                self.first_rank + self.ranks_here > self.world_size:
            raise ConfigError(f"learner.first_rank={self.first_rank} / learner.ranks_here={self.ranks_here} do not fit "
                              f"learner.world_size={self.world_size}")
        if self.world_size == 1:
            return
        if self.minibatch_chunks % self.world_size or self.batch_chunks % self.minibatch_chunks:
            raise ConfigError(f"learner.world_size={self.world_size} needs equal shards: learner.minibatch_chunks "
                              f"({self.minibatch_chunks}) divisible by it and learner.batch_chunks ({self.batch_chunks}) "
                              f"divisible by learner.minibatch_chunks")
        here = self.ranks_here or self.world_size - self.first_rank
        if here < self.world_size and not self.dist_address:
            raise ConfigError("learner.dist_address (host:port of rank 0) is needed when the ranks span hosts "
                              f"(learner.ranks_here={here} < learner.world_size={self.world_size})")


REWARD_FORMS = ("frame", "potential", "potential-state", "transition", "change")   # reward_service/reward_form.py


@dataclass
class RewardConfig:
    arch: str = "inventory"      # reward network: inventory (Crafter's default: the inventory band alone, a step
                                 # that changes nothing there pays 0) | small (any 64×64 frames) | thesis (§3.3.3,
                                 # 256×256); common/models/reward_net.py
    arch_kwargs: str = ""        # JSON object overriding the network's defaults, e.g. {"hud_channels": 6}
                                 # (inventory) or {"channels": [32, 64, 64, 64]} (small)
    form: str = "transition"     # Crafter's default (docs/label-efficiency.md; the VPT preset: frame, the thesis)
                                 # frame: r̂_t = f(o_t), R = Σ_t f (eq. 3.10) | potential: r̂_t = φ(o_{t+1}) − φ(o_t),
                                 # R = φ(last) − φ(first): what changed in the clip | potential-state: R as
                                 # potential, r̂_t = φ(o_{t+1}) | transition: r̂_t = g(o_t, o_{t+1}), the net
                                 # sees both frames, R = Σ_t g: paid for events, not for holding their result
                                 # | change: as transition, the net sees only o_{t+1} − o_t
                                 # (reward_service/reward_form.py)
    ensemble_size: int = 3       # members, each on its own bootstrap resample (Christiano et al.: 3)
    random_response: float = 0.3  # ε: chance the labeller answers at random, in the Bradley–Terry model
                                  # (Christiano et al. and the VPT preset: 0.1; a higher ε bounds what a pair the
                                  # model orders wrongly can cost, so pairs decided by what it cannot see bend it
                                  # less: reward_service/bt_loss.py, docs/label-efficiency.md)
    label_smoothing: float = 0.0  # s: train on μ → (1 − s)μ + s/2; above ε it caps every kind of pair's margin
                                  # at the same finite value (reward_service/bt_loss.py)
    sparsity: float = 0.0        # λ: training adds λ·Σ_t |r̂_t| over both clips of a pair (frame, transition,
                                 # change forms): steps no label needs pay 0, and a certain preference's margin
                                 # stops where its gradient σ(−Δ) meets λ, however often its kind is sampled
    augment_shift: int = 0       # training moves each clip by up to N pixels (edge-replicated random shift;
                                 # reward_service/augment.py); 0 = off
    val_fraction: float = 0.15   # share of preferences held out for validation (by sequence number)
    buffer_size: int = 1000      # train on the most recent N preferences (Christiano et al.: 3000; RAM-bound here)
    batch_size: int = 8          # preference pairs per training step
    lr: float = 0.001            # Adam learning rate (thesis §3.3.3)
    l2_init: float = 0.0001      # initial L2 strength (per member; adapted, see l2_adapt)
    l2_adapt: bool = True        # adapt L2 so that val loss / train loss stays in [l2_ratio_low, l2_ratio_high]
    l2_ratio_low: float = 1.1    # below this ratio L2 is weakened (Christiano et al.: 1.1)
    l2_ratio_high: float = 1.5   # above it L2 is strengthened (Christiano et al.: 1.5)
    grad_clip: float = 10.0      # max gradient norm per step
    steps_per_pref: int = 4      # training steps each new preference earns (the service idles when spent)
    min_prefs: int = 4           # no training before this many training preferences
    eval_every: int = 50         # training steps between validations (and normalisation refits)
    eval_max_pairs: int = 64     # validate on at most this many of the newest validation pairs (and train pairs)
    publish_every: int = 200     # publish weights at least every N steps, else when they beat the published
                                 # weights on the newest held-out pairs (both scored at each validation)
    publish_at_warmup: bool = True  # publish at once after the first step since label number
                                 # learner.reward_warmup_labels came, gate or not: the learner passes over env steps
                                 # until a model that has seen it arrives
    norm_segments: int = 200     # rewards are normalised over frames of the most recent N segments
    norm_max_frames: int = 2048  # at most this many frames for the normalisation statistics
    norm_target_std: float = 1.0  # std of normalised rewards on recent segments (mean 0)
    score_batch: int = 256       # frames per forward pass when scoring
    pretrain: bool = False       # pretrain before continuous training (also `launch.py reward --pretrain`;
                                 # `launch.py all --set reward.pretrain=true`); skipped once done
    pretrain_labels: int = 1000  # --pretrain: train on the first N preferences (thesis: ~1000)...
    pretrain_epochs: int = 200   # ...for this many epochs (thesis: 200)
    pretrain_wait_s: float = 600.0  # --pretrain: wait at most this long for pretrain_labels, then use what exists
    pretrain_patience: int = 20  # stop pretraining after N epochs without a lower val loss (0 = run all epochs)
    demo_dir: str = ""           # demonstrations (the BC format: .mp4 + .jsonl) for demo-vs-agent pretraining
    demo_pairs: int = 0          # demo-vs-agent preferences (demo ≻ agent) added to pretraining; 0 = off
    checkpoint_every_s: float = 30.0  # checkpoint period (ensemble, optimiser, L2, normaliser, last seq)
    figure_every: int = 10       # redraw fig. 4.2 every N published versions (0 = never; demo panel needs demo_dir)
    device: str = "cpu"          # torch device for training and scoring
    threads: int = 1             # torch CPU threads of the reward service

    def validate(self) -> None:
        if self.arch not in ("small", "inventory", "thesis"):
            raise ConfigError(f"reward.arch: expected small|inventory|thesis, got {self.arch!r}")
        if self.form not in REWARD_FORMS:
            raise ConfigError(f"reward.form: expected {'|'.join(REWARD_FORMS)}, got {self.form!r}")
        for name in ("ensemble_size", "buffer_size", "batch_size", "eval_every", "publish_every", "score_batch"):
            if getattr(self, name) < 1:
                raise ConfigError(f"reward.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.random_response < 1.0:
            raise ConfigError(f"reward.random_response must be in [0, 1), got {self.random_response}")
        if not 0.0 <= self.label_smoothing < 1.0:
            raise ConfigError(f"reward.label_smoothing must be in [0, 1), got {self.label_smoothing}")
        if self.augment_shift < 0:
            raise ConfigError(f"reward.augment_shift must be >= 0, got {self.augment_shift}")
        if self.sparsity < 0.0:
            raise ConfigError(f"reward.sparsity must be >= 0, got {self.sparsity}")
        if self.sparsity > 0.0 and self.form.startswith("potential"):
            raise ConfigError(f"reward.sparsity: needs a form whose return sums step rewards, got {self.form!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"reward.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.arch_kwargs:
            try:
                parsed = json.loads(self.arch_kwargs)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"reward.arch_kwargs: not JSON: {exc}") from None
            if not isinstance(parsed, dict):
                raise ConfigError("reward.arch_kwargs: expected a JSON object")


@dataclass
class PreferenceConfig:
    selection: str = "disagreement"  # pair selection: disagreement (of the reward ensemble; random until its first
                                     # weights) | random. docs/label-efficiency.md: random pairs let r̂ drift
    lease_s: float = 120.0       # a leased pair goes back to the pool if no label arrives within this
    max_segments: int = 5000     # disk bound: the oldest never-paired segments are evicted beyond this many
    max_disk_mb: float = 2048.0  # hard cap on clip files: oldest never-paired evicted, then new ones refused
    double_label_fraction: float = 0.0  # share of new pairs sent to two labellers (agreement statistics)
    oversample: int = 10         # disagreement: candidates ranked per pair made (Christiano et al.: 10x)
    random_share: float = 0.25   # disagreement: chance each pair made is a random candidate instead (the ensemble
                                 # never asks about what all members pay alike, right or wrong; docs/label-efficiency.md)
    pairs_per_batch: int = 4     # disagreement: pairs made per ranking (reward weights change slowly)
    max_pairs_per_segment: int = 4  # once no segment is unpaired, reuse each in at most this many pairs (0 = no cap)
    clip_fps: float = 10.0       # frame rate of the viewing clips
    task_text: str = ""          # labeller instructions; "" = the built-in text for env.spec
    max_segment_mb: float = 64.0 # segments/<actor> payloads above this are rejected and counted

    def validate(self) -> None:
        if self.selection not in ("random", "disagreement"):
            raise ConfigError(f"preference.selection: expected random|disagreement, got {self.selection!r}")
        if not 0.0 <= self.random_share <= 1.0:
            raise ConfigError(f"preference.random_share must be in [0, 1], got {self.random_share}")
        if not 0.0 <= self.double_label_fraction <= 1.0:
            raise ConfigError(f"preference.double_label_fraction must be in [0, 1], got {self.double_label_fraction}")
        for name in ("lease_s", "max_disk_mb", "clip_fps", "max_segment_mb"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"preference.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_segments", "oversample", "pairs_per_batch"):
            if getattr(self, name) < 1:
                raise ConfigError(f"preference.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_pairs_per_segment < 0:
            raise ConfigError(f"preference.max_pairs_per_segment must be >= 0, got {self.max_pairs_per_segment}")


@dataclass
class LabelConfig:
    synthetic: str = ""          # "" = human (browser client); oracle|noisy|mistake|skip|equal|myopic
    labeller: str = ""           # labeller id recorded with each label; "" = derived from user/host/pid
    delay_s: float = 0.0         # synthetic: seconds to wait before answering each pair (human speed)
    http_host: str = "127.0.0.1" # browser client: address of the local page
    http_port: int = 8765        # browser client: port of the local page (0 = any free port)
    poll_s: float = 1.0          # seconds between asks when no pair is waiting
    query_timeout_s: float = 10.0  # one pairs/next or labels query; a label is retried until acked
    max_labels: int = 0          # stop after this many labels (0 = until stopped)

    def validate(self) -> None:
        if self.synthetic not in ("", "oracle", "noisy", "mistake", "skip", "equal", "myopic"):
            raise ConfigError(f"label.synthetic: expected oracle|noisy|mistake|skip|equal|myopic, "
                              f"got {self.synthetic!r}")
        if self.delay_s < 0 or self.poll_s <= 0 or self.query_timeout_s <= 0:
            raise ConfigError("label.delay_s must be >= 0, label.poll_s and label.query_timeout_s > 0")
        if not 0 <= self.http_port < 65536:
            raise ConfigError(f"label.http_port must be in [0, 65535], got {self.http_port}")


@dataclass
class BCConfig:
    data: str = ""               # directory of demonstrations
    format: str = "auto"         # demo format: auto (from the first jsonl line) | basalt | crafter
    frame_size: int = 0          # model-input side; 0 = 128 for BASALT (VPT), env.size for Crafter
    seq_len: int = 64            # steps per training sequence; memory carried across sequences (detached)
    batch_size: int = 32         # sequences per optimiser step = parallel episode lanes (thesis table 3.1)
    micro_batch: int = 0         # lanes per forward/backward, gradients summed over the batch (0 = fit the budget)
    memory_budget_gb: float = 0.0    # activation memory per micro-batch (0 = min(4 GB, half of what is available))
    lr: float = 1e-6             # Adam learning rate (table 3.1)
    weight_decay: float = 0.01   # Adam (L2) weight decay (table 3.1)
    kl_weight: float = 0.5       # λ of NLL + λ·KL(π_θ ‖ π_original) (thesis eq. in §3.2, table 3.1)
    max_grad_norm: float = 5.0   # gradient-norm clip (table 3.1)
    epochs: int = 1              # passes over the training episodes (table 3.1)
    max_batches: int = 0         # stop after this many batches (0 = the whole epochs)
    scheduler: bool = True       # ReduceLROnPlateau on the mean training loss (thesis §3.2)
    scheduler_factor: float = 0.1    # LR multiplier on a plateau
    scheduler_patience: int = 50     # scheduler steps without improvement before reducing
    scheduler_min_lr: float = 1e-7   # LR floor
    scheduler_every: int = 100       # batches per scheduler step
    freeze: bool = False         # train only the parameters under trainable_prefixes (the thesis' best run)
    trainable_prefixes: list[str] = field(default_factory=lambda: ["pi_head.", "net.lastlayer."])  # kept with freeze
    val_fraction: float = 0.2    # share of episodes held out for validation (split by episode)
    split_seed: int = 0          # seed of the train/validation split and of the episode order
    val_every: int = 500         # batches between validation passes (0 = only at the end)
    val_max_batches: int = 20    # cap on batches per validation pass (0 = all validation data)
    num_workers: int = 2         # background decoding workers
    worker_kind: str = "process" # process | thread
    prefetch: int = 4            # decoded sequences queued ahead per lane
    skip_null_actions: bool = True   # drop json-level null actions (VPT's loader)
    skip_agent_null: bool = True     # also drop steps that are null in agent space (BASALT baseline)
    cursor_png: str = ""         # cursor image drawn on GUI frames ("" = the built-in 16×16 white arrow)
    checkpoint_every: int = 1000 # batches between resumable checkpoints
    threads: int = 0             # torch CPU threads (0 = torch's default)

    def validate(self) -> None:
        if self.format not in ("auto", "basalt", "crafter"):
            raise ConfigError(f"bc.format: expected auto|basalt|crafter, got {self.format!r}")
        if self.worker_kind not in ("process", "thread"):
            raise ConfigError(f"bc.worker_kind: expected process|thread, got {self.worker_kind!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"bc.val_fraction must be in [0, 1), got {self.val_fraction}")
        for name in ("seq_len", "batch_size", "epochs", "scheduler_every", "prefetch", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"bc.{name} must be >= 1, got {getattr(self, name)}")
        if self.memory_budget_gb < 0:
            raise ConfigError(f"bc.memory_budget_gb must be >= 0, got {self.memory_budget_gb}")
        for name in ("num_workers", "threads", "max_batches", "val_every", "val_max_batches", "micro_batch"):
            if getattr(self, name) < 0:
                raise ConfigError(f"bc.{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    preference: PreferenceConfig = field(default_factory=PreferenceConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    bc: BCConfig = field(default_factory=BCConfig)

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            if hasattr(section, "validate"):
                section.validate()
        critic_policy_config(self)


LABELS_PER_SEGMENT = 1.5   # labels a segment yields: each goes into up to 4 pairs (reuse), 2 segments a pair,
                           # the teacher stops at its budget (docs/label-efficiency.md)


def first_segments_per_env(cfg: Config) -> int:
    """Each env's share of ``actor.first_segments`` (rounded up); -1: the segments for the learner's reward
    warm-up's labels where it trains on the reward model, else none (nothing waits for those labels)."""
    first = cfg.actor.first_segments
    if first < 0:
        first = math.ceil(cfg.learner.reward_warmup_labels / LABELS_PER_SEGMENT) if cfg.learner.reward == "model" else 0
    return -(-first // (cfg.actor.num_actors * cfg.actor.envs_per_actor))


def critic_policy_config(cfg: Config) -> PolicyConfig:
    """The disjoint critic's PolicyConfig: ``cfg.policy`` with ``learner.critic_policy``'s settings applied
    (none for arch=vpt, whose critic is a second copy of the .model file's network)."""
    try:
        overrides = json.loads(cfg.learner.critic_policy or "{}")
    except json.JSONDecodeError as exc:
        raise ConfigError(f"learner.critic_policy: not JSON: {exc}") from None
    if not isinstance(overrides, dict):
        raise ConfigError("learner.critic_policy: expected a JSON object of policy settings")
    if cfg.policy.arch != "vpt_small":
        return cfg.policy
    sizes = {f.name for f in dataclasses.fields(PolicyConfig)} - {"arch", "model_file", "weights_file", "temperature"}
    unknown = set(overrides) - sizes
    if unknown:
        raise ConfigError(f"learner.critic_policy: {sorted(unknown)} are not policy size settings "
                          f"(choose from {sorted(sizes)})")
    critic = dataclasses.replace(cfg.policy)
    for name, value in overrides.items():
        setattr(critic, name, _coerce(f"learner.critic_policy.{name}", value, PolicyConfig.__annotations__[name]))
    try:
        critic.validate()
    except ConfigError as exc:
        raise ConfigError(f"learner.critic_policy: {exc}") from None
    return critic


# ---------------------------------------------------------------- value coercion

def _coerce(path: str, value, annotation):
    """Convert ``value`` (TOML value or CLI string) to the field's declared type, or raise ConfigError."""
    hint = annotation if not isinstance(annotation, str) else eval(annotation, vars(typing) | {"list": list})
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
                return value.lower() in ("true", "1", "yes", "on")
            raise ValueError
        if hint is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise ValueError
            out = float(value)
            if out != out:
                raise ValueError
            return out
        if hint is str:
            if not isinstance(value, (str, int, float)) or isinstance(value, bool):
                raise ValueError
            return str(value)
        if origin is list:
            (item_type,) = typing.get_args(hint)
            if isinstance(value, str):
                value = json.loads(value) if value.strip().startswith("[") else [v for v in value.split(",") if v]
            if not isinstance(value, list):
                raise ValueError
            return [_coerce(path, v, item_type) for v in value]
    except (ValueError, TypeError, json.JSONDecodeError):
        raise ConfigError(f"setting {path}: expected {getattr(hint, '__name__', hint)}, got {value!r}") from None
    raise ConfigError(f"setting {path}: unsupported type {hint}")


def _section_hints(section_cls) -> dict:
    return typing.get_type_hints(section_cls)


def apply_setting(cfg: Config, path: str, value) -> None:
    """Set ``section.key`` on ``cfg`` from a TOML value or a CLI string."""
    section_name, _, key = path.partition(".")
    if not key or not hasattr(cfg, section_name):
        sections = ", ".join(f.name for f in dataclasses.fields(cfg))
        raise ConfigError(f"unknown setting {path!r}: sections are {sections}")
    section = getattr(cfg, section_name)
    hints = _section_hints(type(section))
    if key not in hints:
        known = ", ".join(hints)
        raise ConfigError(f"unknown setting {path!r}: {section_name} has {known}")
    setattr(section, key, _coerce(path, value, hints[key]))


def config_from_dict(data: dict, base: Config | None = None) -> Config:
    cfg = base or Config()
    for section_name, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(f"config file: [{section_name}] must be a table of settings")
        for key, value in values.items():
            apply_setting(cfg, f"{section_name}.{key}", value)
    return cfg


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def dump_toml(cfg: Config) -> str:
    lines = []
    for section_name, values in config_to_dict(cfg).items():
        lines.append(f"[{section_name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------- command line

def build_arg_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with the flags every HPPG process takes; add service-specific flags to it."""
    parser = argparse.ArgumentParser(prog=prog, description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", metavar="FILE.toml", help="TOML config file ([section] key = value)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one setting, e.g. --set learner.max_policy_lag=2 (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh router to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    parser.add_argument("--run-dir", default=None, help="run directory (run.run_dir)")
    parser.add_argument("--run-name", default=None, help="run name; keys live under hppg/<name>/ (run.name)")
    return parser


def load_config(args: argparse.Namespace, flags: dict[str, str] | None = None) -> Config:
    """File, then ``--set`` overrides, then the dedicated flags; validated. Raises ConfigError.

    ``flags`` maps a command's own flags to the settings they set (``{"max_env_steps":
    "learner.max_env_steps"}``); a flag left at None leaves its setting alone.
    """
    cfg = Config()
    if getattr(args, "config", None):
        path = Path(args.config)
        if not path.is_file():
            raise ConfigError(f"--config: no such file {path}")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--config {path}: {exc}") from None
        config_from_dict(data, cfg)
    for item in getattr(args, "overrides", []) or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        apply_setting(cfg, key.strip(), value.strip())
    if getattr(args, "connect", None):
        cfg.transport.connect = list(args.connect)
    if getattr(args, "run_dir", None):
        cfg.run.run_dir = args.run_dir
    if getattr(args, "run_name", None):
        cfg.run.name = args.run_name
    for flag, path in (flags or {}).items():
        if getattr(args, flag, None) is not None:
            section, key = path.split(".")
            setattr(getattr(cfg, section), key, getattr(args, flag))
    cfg.validate()
    return cfg


def save_resolved(cfg: Config, run_dir: str | Path, service: str = "") -> Path:
    """Write the resolved config to ``<run_dir>/config[.<service>].toml``; returns the path."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / (f"config.{service}.toml" if service else "config.toml")
    saved = copy.deepcopy(cfg)
    saved.transport.password = ""   # secrets never go into saved configs (children get it by $HPPG_ZENOH_PASSWORD)
    return atomic_write(path, dump_toml(saved))


def parse_config(parser: argparse.ArgumentParser, argv: list[str],
                 flags: dict[str, str] | None = None) -> tuple[argparse.Namespace, Config]:
    """Parse ``argv`` and load the config (``flags`` as in :func:`load_config`); a bad setting exits with the
    parser's usage error naming it."""
    args = parser.parse_args(argv)
    try:
        return args, load_config(args, flags)
    except ConfigError as exc:
        parser.error(str(exc))
