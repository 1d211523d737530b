"""GAE (learner.gae) against hand values and a straightforward per-episode reference."""
import numpy as np
import pytest
import torch

from learner.gae import dones_from_first, gae_advantages, successors


def reference_gae(rewards, values, next_value, first, next_first, gamma, lam):
    """Loop over one chunk, split at episode starts; bootstrap only at the chunk's end if not done."""
    T = len(rewards)
    first_ext = list(first) + [next_first]
    values_ext = list(values) + [next_value]
    adv = np.zeros(T)
    # episodes inside the chunk: [start, end) with end where first_ext[end] is True or end == T
    starts = [0] + [t for t in range(1, T) if first[t]]
    ends = starts[1:] + [T]
    for s, e in zip(starts, ends):
        ended = first_ext[e]  # the step after the episode's last step starts a new episode
        running = 0.0
        for t in reversed(range(s, e)):
            last = t == e - 1
            if last:
                bootstrap = 0.0 if ended else values_ext[t + 1]
                delta = rewards[t] + gamma * bootstrap - values[t]
                running = delta
            else:
                delta = rewards[t] + gamma * values[t + 1] - values[t]
                running = delta + gamma * lam * running
            adv[t] = running
    return adv, adv + np.asarray(values)


def test_hand_computed_three_steps():
    # r = [1, 0, 2], V = [0.5, 0.2, 0.1], V_next = 0.4, episode ends after step 1 (first at t=2)
    reward = torch.tensor([[1.0, 0.0, 2.0]])
    value = torch.tensor([[0.5, 0.2, 0.1]])
    first = torch.tensor([[True, False, True]])
    done = dones_from_first(first, torch.tensor([False]))
    assert done.tolist() == [[False, True, False]]
    g, l = 0.9, 0.5
    d2 = 2.0 + g * 0.4 - 0.1                 # 2.26, bootstraps from V_next
    d1 = 0.0 + 0.0 - 0.2                     # terminal: no bootstrap
    d0 = 1.0 + g * 0.2 - 0.5                 # 0.68
    a1 = d1                                  # nothing carried across the episode end
    a0 = d0 + g * l * a1                     # 0.68 + 0.45 * -0.2 = 0.59
    adv, target = gae_advantages(reward, value, torch.tensor([0.4]), done, g, l)
    assert adv[0].tolist() == pytest.approx([a0, a1, d2], abs=1e-6)
    assert target[0].tolist() == pytest.approx([a0 + 0.5, a1 + 0.2, d2 + 0.1], abs=1e-6)


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (1.0, 0.0)])
def test_matches_reference_on_random_chunks_with_episode_ends(gamma, lam):
    rng = np.random.default_rng(0)
    B, T = 6, 17
    reward = rng.normal(size=(B, T)).astype(np.float32)
    value = rng.normal(size=(B, T)).astype(np.float32)
    next_value = rng.normal(size=B).astype(np.float32)
    first = rng.random((B, T)) < 0.2
    first[:, 0] = rng.random(B) < 0.5
    next_first = rng.random(B) < 0.5
    assert first[:, 1:].any(), "the test needs episode ends inside chunks"
    done = dones_from_first(torch.from_numpy(first), torch.from_numpy(next_first))
    adv, target = gae_advantages(torch.from_numpy(reward), torch.from_numpy(value), torch.from_numpy(next_value),
                                 done, gamma, lam)
    for b in range(B):
        ref_adv, ref_target = reference_gae(reward[b], value[b], next_value[b], first[b], next_first[b], gamma, lam)
        np.testing.assert_allclose(adv[b].numpy(), ref_adv, atol=1e-5)
        np.testing.assert_allclose(target[b].numpy(), ref_target, atol=1e-5)


def test_lambda_one_gives_discounted_return_minus_value():
    reward = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    value = torch.tensor([[0.3, -0.1, 0.7, 0.2]])
    done = torch.tensor([[False, False, False, True]])
    adv, target = gae_advantages(reward, value, torch.tensor([99.0]), done, 0.5, 1.0)
    returns = [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4, 2 + 0.5 * 3 + 0.25 * 4, 3 + 0.5 * 4, 4.0]
    assert target[0].tolist() == pytest.approx(returns, abs=1e-6)
    assert adv[0].tolist() == pytest.approx([r - v for r, v in zip(returns, value[0].tolist())], abs=1e-6)


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0)])
def test_consecutive_chunks_of_a_stream_get_the_advantages_of_the_one_long_chunk_they_were_cut_from(gamma, lam):
    """A stream cut into chunks of 5 (shuffled, with another stream's and a gap between) gets the same advantages
    as its 15 steps in one chunk: the λ-recursion carries over each chunk end unless an episode ends there; a
    chunk whose successor is missing bootstraps as before."""
    rng = np.random.default_rng(1)
    T, K = 5, 3
    reward = rng.normal(size=(1, T * K)).astype(np.float32)
    value = rng.normal(size=(1, T * K + 1)).astype(np.float32)
    first = rng.random((1, T * K)) < 0.15
    first[0, T] = True                      # an episode starts exactly at the second chunk's first step...
    first[0, 2 * T] = False                 # ...and not at the third's
    whole_done = dones_from_first(torch.from_numpy(first), torch.tensor([False]))
    whole_adv, whole_target = gae_advantages(torch.from_numpy(reward), torch.from_numpy(value[:, :-1]),
                                             torch.from_numpy(value[:, -1]), whole_done, gamma, lam)
    # chunks (stream, seq): a0 a1 a2 from the long one, b7 and b9 of another stream (b8 missing), shuffled
    pieces = {("a", k): k for k in range(K)}
    order = [("b", 9), ("a", 2), ("b", 7), ("a", 0), ("a", 1)]
    other_r, other_v = rng.normal(size=(2, T)).astype(np.float32), rng.normal(size=(2, T + 1)).astype(np.float32)
    rows_r, rows_v, rows_next, rows_first, rows_next_first = [], [], [], [], []
    for stream, seq in order:
        if stream == "a":
            k = pieces[(stream, seq)]
            sl = slice(k * T, (k + 1) * T)
            rows_r.append(reward[0, sl]); rows_v.append(value[0, sl]); rows_next.append(value[0, (k + 1) * T])
            rows_first.append(first[0, sl])
            rows_next_first.append(bool(first[0, (k + 1) * T]) if k + 1 < K else False)
        else:
            j = 0 if seq == 7 else 1
            rows_r.append(other_r[j]); rows_v.append(other_v[j, :T]); rows_next.append(other_v[j, T])
            rows_first.append(np.zeros(T, bool)); rows_next_first.append(False)
    first_bt = torch.from_numpy(np.stack(rows_first))
    done = dones_from_first(first_bt, torch.tensor(rows_next_first))
    succ = successors([s for s, _ in order], [q for _, q in order])
    assert succ.tolist() == [-1, -1, -1, 4, 1]
    adv, target = gae_advantages(torch.from_numpy(np.stack(rows_r)), torch.from_numpy(np.stack(rows_v)),
                                 torch.tensor(rows_next), done, gamma, lam, succ)
    for k, row in ((0, 3), (1, 4), (2, 1)):
        np.testing.assert_allclose(adv[row].numpy(), whole_adv[0, k * T:(k + 1) * T].numpy(), atol=1e-5)
        np.testing.assert_allclose(target[row].numpy(), whole_target[0, k * T:(k + 1) * T].numpy(), atol=1e-5)
    alone, _ = gae_advantages(torch.from_numpy(np.stack(rows_r)), torch.from_numpy(np.stack(rows_v)),
                              torch.tensor(rows_next), done, gamma, lam)
    np.testing.assert_allclose(adv[[0, 2]].numpy(), alone[[0, 2]].numpy(), atol=1e-6)   # b7 → b9: not linked
    np.testing.assert_allclose(adv[3].numpy(), alone[3].numpy(), atol=1e-6)   # a0 → a1: its episode ended there
    assert not torch.allclose(adv[4], alone[4])     # a1 → a2: a1 gains a2's advantages (no episode end between)
