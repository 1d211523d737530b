"""The learner and batch the data-parallel equivalence test uses, built the same in every process."""
from __future__ import annotations

from common.config import LearnerConfig
from tests.ppg_fixtures import collect_round, make_streams, small_vpt_policy


def learner_config() -> LearnerConfig:
    # An aux phase in the same iteration (aux_every=1), two policy epochs, minibatches of 2 chunks: 1 per rank.
    # beta_clone=0: at the aux phase's first step π equals π_before_aux, so the KL's gradient on the policy head
    # is rounding noise, which a fresh Adam (v = 0) turns into steps of ±lr: any two summation orders differ
    # there by ~lr, data-parallel or not. Without the KL term that gradient is exactly 0 in both. Adam's ε = 1e-5
    # (SB3's) for the same reason: where a gradient is nearly 0 (a near-cancelling sum), ε = 1e-8 would turn its
    # rounding into steps of a sizeable share of lr (tests/test_data_parallel.py).
    return LearnerConfig(batch_chunks=4, minibatch_chunks=2, policy_epochs=2, value_epochs=1, aux_epochs=2,
                         aux_every=1, beta_clone=0.0, lr=3e-3, critic_lr=3e-3, aux_lr=3e-3, kl_prior_coef=0.1,
                         adam_eps=1e-5)


def build_models():
    return small_vpt_policy(seed=0), small_vpt_policy(seed=1)


def make_chunks(policy):
    streams = make_streams(policy, 2, seed=5)
    return collect_round(streams, 8) + collect_round(streams, 8)
