"""The update rules against numbers computed by hand."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from dcm_torchrl.modules import QTable
from dcm_torchrl.objectives import (
    DCMLoss,
    MultiQLoss,
    StaticCorrelation,
    TabularQUpdate,
    VDNLoss,
    make_correlation,
    mix,
)
from dcm_torchrl.objectives.correlation import (
    apply_matrix,
    check_row_stochastic,
    exchangeable_mix,
    self_weighted,
    uniform,
)
from dcm_torchrl.transition import Transition


def make(q_values, gamma, alpha, correlation="uniform", self_weight=0.5, **loss_kwargs):
    q_values = torch.tensor(q_values, dtype=torch.float32)  # [n, S, A]
    n, S, A = q_values.shape
    table = QTable(n, S, A)
    table.table.data.copy_(q_values)
    f = make_correlation(correlation, n, self_weight=self_weight)
    loss = DCMLoss(table, f, gamma=gamma, **loss_kwargs)
    return table, loss, TabularQUpdate(loss, alpha=alpha)


def transition(obs, action, reward, next_obs, terminated=None, waiting=None, next_waiting=None):
    obs = torch.tensor(obs)
    B, n = obs.shape
    falses = torch.zeros(B, n, dtype=torch.bool)
    return Transition(
        observation=obs,
        waiting=falses if waiting is None else torch.tensor(waiting),
        action=torch.tensor(action),
        reward=torch.tensor(reward, dtype=torch.float32),
        next_observation=torch.tensor(next_obs),
        next_waiting=falses if next_waiting is None else torch.tensor(next_waiting),
        terminated=torch.zeros(B, dtype=torch.bool)
        if terminated is None
        else torch.tensor(terminated),
        truncated=torch.zeros(B, dtype=torch.bool),
        next_position=torch.zeros(B, n, 2, dtype=torch.int64),
    )


def test_one_robot_is_standard_q_learning_eq1():
    table, _, update = make([[[0.0, 1.0], [2.0, 3.0]]], gamma=0.9, alpha=0.9)
    update.step(transition([[0]], [[1]], [[5.0]], [[1]]))
    # y = 5 + 0.9 * max(2, 3) = 7.7 ; Q = 0.1 * 1 + 0.9 * 7.7 = 7.03
    assert table.table[0, 0, 1].item() == pytest.approx(7.03)
    expected = torch.tensor([[[0.0, 7.03], [2.0, 3.0]]])
    assert torch.allclose(table.table.data, expected)


def test_one_robot_matches_eq1_over_a_random_trajectory():
    gen = torch.Generator().manual_seed(0)
    S, A, alpha, gamma = 6, 3, 0.3, 0.8
    table, _, update = make(torch.zeros(1, S, A).tolist(), gamma=gamma, alpha=alpha)
    reference = torch.zeros(S, A)
    s = 0
    for _ in range(200):
        a = int(torch.randint(0, A, (1,), generator=gen))
        s2 = int(torch.randint(0, S, (1,), generator=gen))
        r = float(torch.randn(1, generator=gen))
        reference[s, a] = (1 - alpha) * reference[s, a] + alpha * (r + gamma * reference[s2].max())
        update.step(transition([[s]], [[a]], [[r]], [[s2]]))
        s = s2
    assert torch.allclose(table.table.data[0], reference, atol=1e-5)


def test_two_robots_by_hand():
    q = [[[1.0, 2.0], [3.0, 0.0], [0.0, 0.0]], [[0.0, 4.0], [5.0, 1.0], [0.0, 0.0]]]
    table, _, update = make(q, gamma=0.9, alpha=0.5)
    update.step(transition([[0, 1]], [[1, 0]], [[-1.0, 2.0]], [[1, 0]]))
    # V_0(1) = 3, V_1(0) = 4, mix = 3.5
    # y_0 = -1 + 0.9 * 3.5 = 2.15 -> 0.5 * 2 + 0.5 * 2.15 = 2.075
    # y_1 =  2 + 0.9 * 3.5 = 5.15 -> 0.5 * 5 + 0.5 * 5.15 = 5.075
    assert table.table[0, 0, 1].item() == pytest.approx(2.075)
    assert table.table[1, 1, 0].item() == pytest.approx(5.075)
    changed = torch.tensor(q) != table.table.data
    assert changed.sum() == 2


def test_three_robots_by_hand():
    q = [[[1.0, 0.0], [0.0, 2.0]], [[0.0, 3.0], [1.0, 1.0]], [[6.0, 0.0], [0.0, 0.0]]]
    table, _, update = make(q, gamma=0.9, alpha=0.9)
    update.step(transition([[0, 1, 0]], [[0, 1, 0]], [[1.0, -1.0, 0.0]], [[1, 0, 0]]))
    # V = (2, 3, 6), mix = 11/3, gamma * mix = 3.3 (targets use the values before the update)
    assert table.table[0, 0, 0].item() == pytest.approx(0.1 * 1 + 0.9 * 4.3)  # 3.97
    assert table.table[1, 1, 1].item() == pytest.approx(0.1 * 1 + 0.9 * 2.3)  # 2.17
    assert table.table[2, 0, 0].item() == pytest.approx(0.1 * 6 + 0.9 * 3.3)  # 3.57


def test_terminated_does_not_bootstrap():
    table, _, update = make([[[0.0], [10.0]], [[0.0], [10.0]]], gamma=0.9, alpha=1.0)
    update.step(transition([[0, 0]], [[0, 0]], [[179.0, 0.0]], [[1, 1]], terminated=[True]))
    assert table.table[:, 0, 0].tolist() == [179.0, 0.0]


def test_duplicate_entries_move_towards_the_mean_target():
    table, _, update = make([[[0.0, 0.0]]], gamma=0.0, alpha=0.5)
    stats = update.step(
        transition([[0], [0], [0]], [[0], [0], [1]], [[10.0], [20.0], [4.0]], [[0], [0], [0]])
    )
    # entry (0, 0): mean target 15 -> 0.5 * 15 ; entry (0, 1): 0.5 * 4
    assert table.table[0, 0].tolist() == [7.5, 2.0]
    share, dq = stats["share"], stats["dq"]  # per sample; share = 1 / count(entry)
    assert share.sum().item() == pytest.approx(2.0)  # two distinct entries
    assert (share * dq).sum().item() == pytest.approx(9.5)


def _waiting_case(mode):
    # Robot 1 waits in its holding state 2, where its (learned) values are [2, 0].
    q = [[[0.0, 0.0], [4.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0], [2.0, 0.0]]]
    table, _, update = make(q, gamma=0.5, alpha=1.0, waiting=mode, waiting_reward=-1.0)
    update.step(
        transition(
            [[0, 2]],
            [[0, 0]],
            [[-1.0, 0.0]],
            [[1, 2]],
            waiting=[[False, True]],
            next_waiting=[[False, True]],
        )
    )
    return table.table.data


def test_waiting_frozen():
    q = _waiting_case("frozen")
    assert q[0, 0, 0].item() == pytest.approx(-1 + 0.5 * (4 + 2) / 2)  # holder's V counts
    assert q[1, 2].tolist() == [2.0, 0.0]  # holder not updated


def test_waiting_excluded():
    q = _waiting_case("excluded")
    assert q[0, 0, 0].item() == pytest.approx(-1 + 0.5 * 4)  # mix over acting robots only
    assert q[1, 2].tolist() == [2.0, 0.0]


def test_waiting_learn():
    q = _waiting_case("learn")
    assert q[0, 0, 0].item() == pytest.approx(-1 + 0.5 * 3)
    assert q[1, 2, 0].item() == pytest.approx(-1 + 0.5 * 3)  # waiting reward -1, same mix


def test_iql_ignores_the_other_robots_values():
    q = [[[0.0], [1.0]], [[0.0], [100.0]]]
    table, _, update = make(q, gamma=0.5, alpha=1.0, correlation="identity")
    update.step(transition([[0, 0]], [[0, 0]], [[0.0, 0.0]], [[1, 1]]))
    assert table.table[:, 0, 0].tolist() == [0.5, 50.0]


@pytest.mark.parametrize("correlation", ["uniform", "identity", "self"])
def test_three_robots_match_a_plain_python_loop_over_a_random_trajectory(correlation):
    """Eq. 2 written out robot by robot, f entry by entry, against the batched step (n = 3)."""
    n, S, A, alpha, gamma = 3, 4, 3, 0.4, 0.8
    f = make_correlation(correlation, n, self_weight=0.6)().tolist()  # [n][n]
    table, _, update = make(
        torch.zeros(n, S, A).tolist(), gamma, alpha, correlation, self_weight=0.6
    )
    reference = [[[0.0] * A for _ in range(S)] for _ in range(n)]  # Q_i(s, a)
    g = torch.Generator().manual_seed(5)
    for _ in range(100):
        s, s2 = torch.randint(0, S, (2, n), generator=g).tolist()
        a = torch.randint(0, A, (n,), generator=g).tolist()
        r = (torch.randn(n, generator=g) * 5).tolist()
        V = [max(reference[j][s2[j]]) for j in range(n)]
        y = [r[i] + gamma * sum(f[i][j] * V[j] for j in range(n)) for i in range(n)]
        for i in range(n):
            q = reference[i][s[i]][a[i]]
            reference[i][s[i]][a[i]] = (1 - alpha) * q + alpha * y[i]
        update.step(transition([s], [a], [r], [s2]))
    assert torch.allclose(table.table.data, torch.tensor(reference), atol=1e-4)


def test_loss_module_forward_and_gradient_step_agree_with_tabular_step():
    """SGD on the loss with learning rate ``n alpha`` is the tabular step (here n = 3).

    The loss averages ``0.5 delta^2`` over the ``n`` updated samples, so ``dloss/dQ_i =
    -delta_i / n``: a step of ``n alpha`` times the gradient moves ``Q_i`` by ``alpha delta_i``.
    """
    q = torch.tensor(
        [
            [[1.0, 2.0], [3.0, 0.0], [0.0, 0.0]],
            [[0.0, 4.0], [5.0, 1.0], [0.0, 0.0]],
            [[2.0, -1.0], [0.0, 6.0], [1.0, 1.0]],
        ]
    )
    n, alpha = 3, 0.5
    table, loss, _ = make(q.tolist(), gamma=0.9, alpha=alpha)
    exact, _, update = make(q.tolist(), gamma=0.9, alpha=alpha)
    obs, act, nxt = [[0, 1, 2]], [[1, 0, 1]], [[1, 0, 1]]
    reward = [[-1.0, 2.0, 0.5]]
    td = TensorDict(
        {
            ("agents", "observation"): torch.tensor(obs),
            ("agents", "action"): torch.tensor(act),
            ("agents", "waiting"): torch.zeros(1, n, dtype=torch.bool),
            ("next", "agents", "observation"): torch.tensor(nxt),
            ("next", "agents", "reward"): torch.tensor(reward).unsqueeze(-1),
            ("next", "terminated"): torch.zeros(1, 1, dtype=torch.bool),
        },
        batch_size=[1],
    )
    out = loss(td)
    # V = (3, 4, 6), mix = 13/3, gamma * mix = 3.9; Q taken = (2, 5, 1)
    delta = torch.tensor([-1 + 3.9 - 2, 2 + 3.9 - 5, 0.5 + 3.9 - 1])
    assert torch.allclose(out["td_error"][0], delta, atol=1e-5)
    assert out["loss_value"].item() == pytest.approx(0.5 * delta.pow(2).mean().item(), rel=1e-5)
    out["loss_value"].backward()
    with torch.no_grad():
        table.table -= n * alpha * table.table.grad
    update.step(transition(obs, act, reward, nxt))
    assert torch.allclose(table.table.data, exact.table.data, atol=1e-6)
    assert (exact.table.data != q).sum() == n  # exactly the taken entries moved


def test_correlation_matrices():
    assert torch.allclose(uniform(4), torch.full((4, 4), 0.25))
    f = self_weighted(3, 0.6)
    assert torch.allclose(f, torch.tensor([[0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]]))
    assert self_weighted(1, 0.3).tolist() == [[1.0]]
    assert self_weighted(3, 0.6, torch.float64).dtype == torch.float64
    with pytest.raises(ValueError, match="sum to 1"):
        StaticCorrelation(torch.tensor([[0.5, 0.2], [0.5, 0.5]]))
    with pytest.raises(ValueError, match="non-negative"):
        check_row_stochastic(torch.tensor([[1.5, -0.5], [0.5, 0.5]]))
    with pytest.raises(ValueError, match="unknown correlation 'bogus'"):
        make_correlation("bogus", 2)
    # Any row-stochastic matrix is accepted.
    m = torch.rand(5, 5)
    StaticCorrelation(m / m.sum(-1, keepdim=True))


def test_multiqloss_is_the_dcm_loss():
    assert MultiQLoss is DCMLoss


def test_vdn_by_hand():
    q = torch.tensor([[[1.0, 0.0], [2.0, 0.0]], [[3.0, 0.0], [0.0, 4.0]]])
    table = QTable(2, 2, 2)
    table.table.data.copy_(q)
    update = TabularQUpdate(VDNLoss(table, gamma=0.5), alpha=0.5)
    update.step(transition([[0, 0]], [[0, 0]], [[1.0, 2.0]], [[1, 1]]))
    # delta = (1 + 2) + 0.5 * (V_0(1)=2 + V_1(1)=4) - (Q_0=1 + Q_1=3) = 2, every entry moves 0.5 * 2
    assert table.table[:, 0, 0].tolist() == [2.0, 4.0]
    assert (table.table.data != q).sum() == 2


def test_vdn_excluded_drops_waiting_robots_from_the_sums():
    table = QTable(2, 3, 1)
    table.table.data.copy_(torch.tensor([[[1.0], [2.0], [0.0]], [[0.0], [0.0], [5.0]]]))
    update = TabularQUpdate(VDNLoss(table, gamma=0.5, waiting="excluded"), alpha=1.0)
    update.step(transition([[0, 2]], [[0, 0]], [[1.0, 0.0]], [[1, 2]], waiting=[[False, True]]))
    # delta = 1 + 0.5 * 2 - 1 = 1 (robot 1's values 5 are left out); robot 1 is not updated
    assert table.table[:, :, 0].tolist() == [[2.0, 2.0, 0.0], [0.0, 0.0, 5.0]]


def test_hysteresis_uses_beta_for_negative_mean_errors():
    table, loss, _ = make([[[0.0, 10.0]]], gamma=0.0, alpha=0.5)
    update = TabularQUpdate(loss, alpha=0.5, beta=0.1)
    update.step(transition([[0], [0]], [[0], [1]], [[10.0], [0.0]], [[0], [0]]))
    assert table.table[0, 0].tolist() == pytest.approx([5.0, 9.0])  # +0.5 * 10 ; -0.1 * 10
    # Duplicates: targets 10 and -30 on the same entry, mean error -10 -> the beta rate
    update.step(transition([[0], [0]], [[0], [0]], [[10.0 + 5.0], [-30.0 + 5.0]], [[0], [0]]))
    assert table.table[0, 0, 0].item() == pytest.approx(5.0 + 0.1 * (-10.0))


def test_neighbors_matrix_on_a_small_layout():
    from dcm_torchrl.objectives.correlation import NeighborCorrelation, neighbors

    position = torch.tensor([[[0, 0], [0, 1], [5, 5]]])  # [B=1, n=3, 2]
    f = neighbors(position, radius=1.5)
    assert f[0].tolist() == [[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]]
    f = NeighborCorrelation(3, radius=10.0)(position)
    assert torch.allclose(f, torch.full((1, 3, 3), 1 / 3))
    assert torch.equal(neighbors(position, 0.0)[0], torch.eye(3))
    check_row_stochastic(neighbors(torch.randint(0, 10, (50, 6, 2)), 3.0))


def test_dcm_with_neighbors_uses_the_next_positions():
    q = [[[0.0], [4.0]], [[0.0], [8.0]]]
    table = QTable(2, 2, 1)
    table.table.data.copy_(torch.tensor(q))
    loss = DCMLoss(table, make_correlation("neighbors", 2, radius=1.0), gamma=0.5)
    t = transition([[0, 0]], [[0, 0]], [[0.0, 0.0]], [[1, 1]])
    far = t._replace(next_position=torch.tensor([[[0, 0], [9, 9]]]))
    near = t._replace(next_position=torch.tensor([[[0, 0], [0, 1]]]))
    TabularQUpdate(loss, alpha=1.0).step(far)
    assert table.table[:, 0, 0].tolist() == [2.0, 4.0]  # each on its own: 0.5 * V_i
    table.table.data.copy_(torch.tensor(q))
    TabularQUpdate(loss, alpha=1.0).step(near)
    assert table.table[:, 0, 0].tolist() == [3.0, 3.0]  # 0.5 * (4 + 8) / 2


def test_float64_tables_update_exactly():
    table = QTable(1, 1, 2).double()
    table.table.data.copy_(torch.tensor([[[0.0, 10.0]]], dtype=torch.float64))
    loss = DCMLoss(table, make_correlation("identity", 1).double(), gamma=0.0)
    update = TabularQUpdate(loss, alpha=0.5, beta=0.1)
    t = transition([[0], [0]], [[0], [1]], [[10.0], [0.0]], [[0], [0]])
    update.step(t._replace(reward=t.reward.double()))
    assert table.table.dtype == torch.float64
    assert table.table[0, 0].tolist() == [5.0, 10.0 - 0.1 * 10.0]  # beta exactly 0.1


@pytest.mark.parametrize("beta", [None, 0.1])
def test_one_env_per_run_shortcut_gives_the_general_rule_exactly(beta):
    """With one sample per (run, robot) row no entry repeats; the shortcut must not change a bit."""
    from dcm_torchrl.objectives.tabular import _scatter_mean, _step_unique

    g = torch.Generator().manual_seed(0)
    size, N = 64, 16
    index = torch.randperm(size, generator=g)[:N]  # distinct entries
    table = torch.randn(size, generator=g)
    delta = torch.randn(N, generator=g) * 10
    weight = (torch.rand(N, generator=g) < 0.7).float()
    general, short = table.clone(), table.clone()
    counts, sums = torch.zeros(size), torch.zeros(size)
    dq_a, share_a = _scatter_mean(
        general, counts, sums, index, table[index], delta, weight, 0.3, beta
    )
    dq_b, share_b = _step_unique(short, index, table[index], delta, weight, 0.3, beta)
    assert torch.equal(general, short)
    assert torch.equal(dq_a, dq_b) and torch.equal(share_a, share_b)
    assert counts.abs().sum() == 0 and sums.abs().sum() == 0  # scratch left zeroed


@pytest.mark.parametrize(
    "matrix",
    [
        uniform(4),
        torch.eye(4),
        self_weighted(4, 0.7),
        torch.softmax(torch.randn(4, 4, generator=torch.Generator().manual_seed(0)), -1),
    ],
    ids=["uniform", "identity", "self", "dense"],
)
def test_mix_is_the_matrix_product(matrix):
    """The O(n) path for a I + b 11^T (and the product for any other f) is sum_j f(i,j) x_j."""
    corr = StaticCorrelation(matrix)
    assert (corr.form is None) == (not _exchangeable(corr.matrix))
    x = torch.randn(5, 4)
    f = corr()  # [n, n]
    assert torch.allclose(mix(f, x, corr.form), x @ f.T, atol=1e-6)
    assert torch.equal(mix(f, x), apply_matrix(f, x))  # without the form: the product itself
    if corr.form is not None:  # the named fast path is what mix uses for this form
        assert torch.equal(mix(f, x, corr.form), exchangeable_mix(x, *corr.form))


def test_the_fast_path_equals_the_matrix_product_for_every_exchangeable_form():
    """a I + b 11^T for many (a, b), batched, in float64: the O(n) path is the matrix product."""
    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 3, 8, 17):
        for a, b in ((0.0, 1.0 / n), (1.0, 0.0), (0.3, 0.7 / n), (0.9, 0.1 / n)):
            f = a * torch.eye(n, dtype=torch.float64) + b * torch.ones(n, n, dtype=torch.float64)
            x = torch.randn(6, n, generator=g, dtype=torch.float64) * 100
            assert torch.allclose(exchangeable_mix(x, a, b), x @ f.T, rtol=1e-12, atol=1e-10)


def _exchangeable(matrix):
    off = matrix[~torch.eye(4, dtype=torch.bool)]
    return bool((matrix.diagonal() == matrix[0, 0]).all() and (off == off[0]).all())


def test_a_loaded_matrix_gets_its_own_form():
    corr = StaticCorrelation(uniform(3))
    corr.load_state_dict(StaticCorrelation(torch.eye(3)).state_dict())
    assert corr.form == (1.0, 0.0)
    x = torch.randn(2, 3)
    assert torch.equal(mix(corr(), x, corr.form), x)


class _MatrixOnly(torch.nn.Module):
    """A correlation that only returns its matrix (no ``form``), as user code may write."""

    def __init__(self, matrix):
        super().__init__()
        self.matrix = matrix

    def forward(self, position=None):
        return self.matrix


@pytest.mark.parametrize("waiting", ["frozen", "excluded"])
def test_a_correlation_without_form_gives_the_same_targets(waiting):
    matrix = self_weighted(3, 0.6)
    g = torch.Generator().manual_seed(1)
    args = (
        torch.randn(6, 3, generator=g),  # q_taken
        torch.randn(6, 3, 4, generator=g),  # next_q
        torch.randn(6, 3, generator=g),  # reward
        torch.rand(6, generator=g) < 0.3,  # terminated
        torch.rand(6, 3, generator=g) < 0.4,  # waiting
    )
    fast = DCMLoss(QTable(3, 5, 4), StaticCorrelation(matrix), gamma=0.9, waiting=waiting)
    plain = DCMLoss(QTable(3, 5, 4), _MatrixOnly(matrix), gamma=0.9, waiting=waiting)
    (d_fast, u_fast), (d_plain, u_plain) = fast.td_error(*args), plain.td_error(*args)
    assert torch.allclose(d_fast, d_plain, atol=1e-5) and torch.equal(u_fast, u_plain)


def test_step_size_decay_moves_alpha_and_beta_along_the_schedule():
    """Issue 13: alpha_t = alpha (final / alpha)^(t / k) after a delay; beta scales with it.

    One robot, Q(0, 1) = 1, reward 5, gamma 0.9, next max Q = 3: y = 7.7, delta = 6.7; at the
    schedule's end alpha_t = 0.05, so Q(0, 1) = 1 + 0.05 * 6.7 = 1.335. A negative error moves
    with beta * alpha_t / alpha = 0.1 * 0.1 = 0.01.
    """
    from dcm_torchrl.modules.exploration import Schedule

    table, loss, _ = make([[[0.0, 1.0], [2.0, 3.0]]], gamma=0.9, alpha=0.5)
    update = TabularQUpdate(
        loss, alpha=0.5, beta=0.1, schedule=Schedule(0.5, 0.05, 10, "geometric", 4)
    )
    update.set_step(4)  # the delay: still alpha
    assert update.current_alpha == pytest.approx(0.5)
    update.set_step(9)  # half-way: the geometric mean
    assert update.current_alpha == pytest.approx(0.5 * 0.1**0.5)
    update.set_step(14)
    assert update.current_alpha == pytest.approx(0.05)
    update.step(transition([[0]], [[1]], [[5.0]], [[1]]))
    assert table.table[0, 0, 1].item() == pytest.approx(1.0 + 0.05 * 6.7)
    update.step(transition([[1]], [[0]], [[-10.0]], [[1]]))  # y = -10 + 2.7 = -7.3, delta -9.3
    assert table.table[0, 1, 0].item() == pytest.approx(2.0 - 0.01 * 9.3)
