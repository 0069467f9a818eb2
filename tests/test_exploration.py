"""Boltzmann selection: the right distribution, stable for large Q, seeded, greedy in eval."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dcm_torchrl.modules import BoltzmannPolicy, EpsilonGreedyPolicy


def test_boltzmann_matches_softmax():
    q = torch.tensor([1.0, 0.0, -1.0, 2.0])
    policy = BoltzmannPolicy(temperature=1.0, seed=0)
    draws = policy.sample(q.expand(200_000, 4))
    freq = torch.bincount(draws, minlength=4).float() / draws.numel()
    assert torch.allclose(freq, torch.softmax(q, -1), atol=0.005)


def test_temperature_scales_the_logits():
    q = torch.tensor([2.0, 0.0])
    policy = BoltzmannPolicy(temperature=4.0, seed=1)
    freq = policy.sample(q.expand(100_000, 2)).float().mean()
    assert abs(freq - torch.softmax(q / 4.0, -1)[1]) < 0.005


def test_huge_q_values_do_not_overflow():
    q = torch.tensor([[180.0, 179.0, -90.0, 1e4]])
    assert torch.isinf(torch.exp(q)).any()  # the naive formula would overflow
    a = BoltzmannPolicy(seed=0).sample(q.expand(1000, 4))
    assert (a == 3).all()
    close = torch.tensor([180.0, 179.0, -90.0, -90.0]).expand(100_000, 4)
    freq = (BoltzmannPolicy(seed=0).sample(close) == 1).float().mean()
    assert abs(freq - torch.softmax(close[0], -1)[1]) < 0.01


def test_seeded_and_reproducible():
    q = torch.randn(64, 8, 4)
    a = BoltzmannPolicy(seed=5).sample(q)
    b = BoltzmannPolicy(seed=5).sample(q)
    c = BoltzmannPolicy(seed=6).sample(q)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_greedy_under_deterministic_exploration():
    q = torch.tensor([[[0.0, 3.0, 1.0, 2.0], [5.0, 0.0, 0.0, 0.0]]])
    td = TensorDict({("agents", "action_value"): q}, batch_size=[1])
    for policy in (BoltzmannPolicy(seed=0), EpsilonGreedyPolicy(epsilon=1.0, seed=0)):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            assert policy(td.clone())["agents", "action"].tolist() == [[1, 0]]


def test_epsilon_greedy_rate():
    q = torch.tensor([0.0, 1.0, 0.0, 0.0]).expand(100_000, 4)
    a = EpsilonGreedyPolicy(epsilon=0.2, seed=0).sample(q)
    assert abs((a == 1).float().mean() - (0.8 + 0.2 / 4)) < 0.01


def test_schedules():
    from dcm_torchrl.modules import Schedule

    lin = Schedule(1.0, 0.05, steps=100, kind="linear")
    assert [lin(0), lin(50), lin(100), lin(1000)] == [1.0, 0.525, 0.05, 0.05]
    geo = Schedule(100.0, 1.0, steps=10, kind="geometric")
    assert geo(0) == 100.0 and abs(geo(5) - 10.0) < 1e-9 and abs(geo(10) - 1.0) < 1e-9
    assert Schedule(0.3)(10**6) == 0.3 and Schedule(0.3, 0.1, steps=0)(5) == 0.3
    with pytest.raises(ValueError, match="positive"):
        Schedule(0.0, 1.0, steps=10, kind="geometric")


def test_policies_follow_their_schedule():
    from dcm_torchrl.modules import Schedule

    p = BoltzmannPolicy(schedule=Schedule(100.0, 1.0, 10, "geometric"), seed=0)
    assert p.temperature == 100.0
    p.set_step(10)
    assert p.temperature == 1.0
    e = EpsilonGreedyPolicy(schedule=Schedule(1.0, 0.0, 4), seed=0)
    e.set_step(2)
    assert e.epsilon == 0.5


@pytest.mark.parametrize("kind", ["generator", "counter_rng"])
def test_greedy_random_ties_is_uniform_over_exactly_the_maxima(kind):
    """Ties go to each maximum equally often, never to a non-maximum however close, and a
    unique maximum is always chosen; with a torch.Generator and with the counter-based RNG."""
    from dcm_torchrl.modules import greedy_random_ties
    from dcm_torchrl.rng import CounterRNG, env_keys

    patterns = torch.tensor(
        [
            [1.0, 3.0, 3.0, 0.0],  # two adjacent maxima
            [3.0, 1.0, 3.0, 3.0],  # three, apart
            [0.0, 0.0, 0.0, 0.0],  # all tied: a zero-initialised table
            [-90.0, 180.0, 180.0 - 2**-16, 180.0],  # float32's next value below is no tie
            [-5.0, 0.0, -5.0, -1e-6],  # a unique maximum, the others close below
            [0.0, 0.0, 0.0, 5.0],  # a unique maximum last (the end of the cumsum)
            [5.0, 4.0, 4.0, 4.0],  # a unique maximum first
        ]
    )
    draws = 20_000
    q = patterns.expand(draws, *patterns.shape)  # [draws, patterns, A]
    if kind == "generator":
        rng = torch.Generator().manual_seed(0)
    else:
        rng = CounterRNG(env_keys([0], per_run=draws))
    a = greedy_random_ties(q, rng)
    assert a.shape == (draws, len(patterns))
    for row, actions in zip(patterns, a.T, strict=True):
        counts = torch.bincount(actions, minlength=4)
        maxima = row == row.max()
        assert counts[~maxima].sum() == 0, (row, counts)  # never a non-maximum
        k = int(maxima.sum())
        expected = draws / k
        observed = counts[maxima].double()
        assert ((observed / draws - 1 / k).abs() < 0.015).all(), (row, counts)
        chi2 = ((observed - expected) ** 2 / expected).sum()
        assert chi2 < 22, (row, counts)  # k - 1 <= 3 degrees of freedom: p < 1e-4 beyond
    # Two robots facing the same tie break it independently: each pair of maxima equally often.
    twins = torch.tensor([[1.0, 3.0, 3.0, 0.0]] * 2).expand(draws, 2, 4)
    pair = greedy_random_ties(twins, rng)
    joint = torch.bincount(pair[:, 0] * 4 + pair[:, 1], minlength=16).view(4, 4)
    assert joint.sum() == joint[1:3, 1:3].sum() == draws
    assert ((joint[1:3, 1:3] / draws - 0.25).abs() < 0.015).all(), joint


def _unclamped_boltzmann_pick(q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The sampler as it was written before the exponent clamp and the A - 1 comparisons:
    ``exp(z - max z)``, ATen's cumsum, a count over the last dim, clamped (T = 1)."""
    weights = torch.exp(q - q.amax(-1, keepdim=True))
    cum = weights.cumsum(-1)
    return (cum <= (u * cum[..., -1]).unsqueeze(-1)).sum(-1).clamp_max(q.shape[-1] - 1)


def test_raising_tiny_exponents_changes_no_boltzmann_draw():
    """With 4 actions, exponents below ``MIN_EXPONENT`` (denormal weights, slow on a CPU) are
    raised to it; no draw changes against the unclamped sampler, at the smallest and largest
    uniforms either, for Q values in the hundreds."""
    from dcm_torchrl.modules.exploration import _pick, boltzmann_sample
    from dcm_torchrl.rng import CounterRNG, env_keys

    gen = torch.Generator().manual_seed(3)
    q = torch.randint(-300, 300, (4096, 8, 4), generator=gen).float()  # [K, n, A]
    q[::7] = q[::7] * 0.31  # and values between the integers
    q[::11, :, 1] = q[::11, :, 0]  # ties at the top
    rng = CounterRNG(env_keys([0], 4096))
    tiny = torch.exp(q - q.amax(-1, keepdim=True)) < torch.finfo(torch.float32).tiny
    assert tiny.float().mean() > 0.3  # denormal and zero weights are common here
    for counter in range(5):
        rng.counter = counter
        u = rng.uniform((8,))  # [K, n], what boltzmann_sample draws
        assert torch.equal(boltzmann_sample(q, 1.0, rng), _unclamped_boltzmann_pick(q, u))
    z = q - q.amax(-1, keepdim=True)
    clamped = torch.exp(z.clamp_min(-87.0))
    for value in (2.0**-25, 1 - 2.0**-25, 1e-12):  # CounterRNG's extremes, a Generator's clamp
        u = torch.full((4096, 8), value)
        assert torch.equal(_pick(clamped, u), _unclamped_boltzmann_pick(q, u))


def test_more_than_four_actions_keep_the_exact_exponents(monkeypatch):
    """A constructed 6-action case where raising a tiny exponent changes the draw (the first
    two weights sum to exactly 2**-74, and rounding ties carry the difference up): beyond
    ``EXACT_CLAMP_ACTIONS`` the sampler keeps the exact exponents and draws as before."""
    from dcm_torchrl.modules import exploration
    from dcm_torchrl.modules.exploration import EXACT_CLAMP_ACTIONS, MIN_EXPONENT, _pick

    q = torch.tensor([[-51.426483154296875, -53.371910095214844, -200.0, -14.55608081817627,
                       -14.93079662322998, 0.0]])  # fmt: skip
    u = torch.tensor([13.5 * 2**-24])
    assert q.shape[-1] > EXACT_CLAMP_ACTIONS
    raised = torch.exp((q - q.amax(-1, keepdim=True)).clamp_min(MIN_EXPONENT))
    assert _pick(raised, u).item() != _unclamped_boltzmann_pick(q, u).item()  # the case is real
    monkeypatch.setattr(exploration, "_uniform", lambda shape, *args, **kw: u.view(shape))
    drawn = exploration.boltzmann_sample(q, 1.0, torch.Generator())
    assert torch.equal(drawn, _unclamped_boltzmann_pick(q, u))


def _table_and_index(R: int, n: int, S: int, A: int, envs: int, seed: int = 0):
    """Every row of an ``[R, n, S, A]`` table as ``[R n S, A]`` (integer-valued, so with ties,
    and in the hundreds) and each sample's row ``[R envs, n]`` (run-major, robot i's block)."""
    gen = torch.Generator().manual_seed(seed)
    table = torch.randint(-200, 200, (R * n * S, A), generator=gen).float()
    table[::3] = table[::3].round(decimals=-2)  # many ties, and whole tied rows
    state = torch.randint(0, S, (R, envs, n), generator=gen)
    base = (torch.arange(R).view(R, 1, 1) * n + torch.arange(n)) * S  # [R, 1, n]
    return table, (state + base).view(R * envs, n)


@pytest.mark.parametrize("kind", ["boltzmann", "epsilon_greedy"])
@pytest.mark.parametrize("per_run", [False, True])
@pytest.mark.parametrize("A", [4, 6])
def test_sampling_from_the_table_rows_equals_sampling_the_gathered_values(kind, per_run, A):
    """``sample_rows`` (the per-row work once per table row) against ``sample`` of the
    gathered values: the same actions bit for bit, from the same stream position, with one
    value and with a grid's value per run, over several steps."""
    from dcm_torchrl.modules import Schedule
    from dcm_torchrl.ops import take_rows

    R, n, S, envs = 2, 3, 5, 7  # 30 table rows, 42 samples
    seeds = [3, 4]

    def make():
        if kind == "boltzmann":
            policy = BoltzmannPolicy(temperature=7.0, seeds=seeds)
            values = [Schedule(0.5), Schedule(30.0, 2.0, steps=3)]
        else:
            policy = EpsilonGreedyPolicy(epsilon=0.3, seeds=seeds)
            values = [Schedule(0.1), Schedule(0.9, 0.2, steps=3)]
        if per_run:
            policy.set_run_values(values)
        return policy

    rows_policy, gathered_policy = make(), make()
    for step in range(4):
        table, index = _table_and_index(R, n, S, A, envs, seed=step)
        for policy in (rows_policy, gathered_policy):
            policy.set_step(step)
        from_rows = rows_policy.sample_rows(table, index)
        from_values = gathered_policy.sample(take_rows(table, index))
        assert torch.equal(from_rows, from_values)
        assert rows_policy.rng.counter == gathered_policy.rng.counter == step + 1
    assert from_rows.shape == (R * envs, n)
    if not per_run:  # one run's one sample (a 0-dim index): one action, 0-dim, as sample's
        kind_class = type(rows_policy)
        single, twin = kind_class(seed=3), kind_class(seed=3)
        one = single.sample_rows(table, index[0, 0])
        assert one.shape == () and one == twin.sample(table[index[0, 0]])
