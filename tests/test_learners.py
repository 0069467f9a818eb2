"""The learner seam: what the trainer uses, and the same learner fed by TorchRL's own pieces."""

from __future__ import annotations

import json
import re

import pytest
import torch
from helpers import config
from tensordict.nn import TensorDictSequential

from dcm_torchrl.algorithms import build_learner
from dcm_torchrl.envs import MovingTargetEnv, make_env
from dcm_torchrl.evaluation import GreedyEvaluator
from dcm_torchrl.learners import Learner, NeuralLearner, TabularLearner, tensordict_from_transition
from dcm_torchrl.modules import EpsilonGreedyPolicy, OneHotMLP, QTable, Schedule, q_value_module
from dcm_torchrl.objectives import DCMLoss, make_correlation


def _learner_and_env(*overrides, num_envs=8):
    cfg = config("robots=3", f"num_envs={num_envs}", *overrides)
    env = make_env(cfg.env, n_robots=cfg.robots, num_envs=num_envs, seed=4)
    return build_learner(cfg.algo, env, seed=4), env


def test_update_on_torchrl_tensordicts_is_the_lean_step():
    """Stepping the env through TorchRL's public API and updating from its TensorDicts gives
    bit for bit the tables and diagnostics of the trainer's lean path."""
    for algo in ("dcm", "vdn", "hysteretic"):
        lean_learner, lean_env = _learner_and_env(f"algo={algo}")
        td_learner, td_env = _learner_and_env(f"algo={algo}")
        assert isinstance(td_learner, Learner)
        actions = torch.randint(0, 4, (120, 8, 3), generator=torch.Generator().manual_seed(0))
        lean_env.reset()
        td = td_env.reset()
        for action in actions:
            t = lean_env.step_tensors(action)
            lean_env.reset_finished(t.terminated | t.truncated)
            td["agents", "action"] = action
            out, td = td_env.step_and_maybe_reset(td)
            a, b = lean_learner.update(t), td_learner.update(out)
            assert torch.equal(a["dq"], b["dq"]) and torch.equal(a["share"], b["share"])
        assert torch.equal(lean_learner.q_table.table, td_learner.q_table.table), algo
        assert lean_learner.q_table.table.abs().sum() > 0


def test_the_tabular_dcm_trains_from_a_torchrl_collector_and_replay_buffer():
    """docs/algorithm.md, "Using the pieces from TorchRL": Collector -> replay buffer -> update."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    env = MovingTargetEnv(n_robots=2, num_envs=16, grid_size=5, seed=0)
    learner = build_learner(config("robots=2").algo, env, seed=0)
    policy = TensorDictSequential(q_value_module(learner.q_table), learner.policy)
    collector = Collector(
        env,
        policy,
        frames_per_batch=16 * 20,
        total_frames=16 * 20 * 5,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=256)
    before = learner.q_table.table.detach().clone()
    for batch in collector:  # [B, T] transitions in TorchRL's multi-agent layout
        buffer.extend(batch.reshape(-1))
        sample = buffer.sample()  # [256]
        previous = learner.q_table.table.detach().clone()
        stats = learner.update(sample)
        now = learner.q_table.table.detach()
        # The entries that moved are among the (robot, state, action) the sample updated...
        acting = ~sample["agents", "waiting"]  # [256, n]
        robot = torch.arange(2).expand_as(acting)
        hit = set(
            zip(
                robot[acting].tolist(),
                sample["agents", "observation"][acting].tolist(),
                sample["agents", "action"][acting].tolist(),
                strict=True,
            )
        )
        moved = {tuple(i) for i in (now != previous).nonzero().tolist()}
        assert moved and moved <= hit
        # ... and the diagnostics count each moved entry once, with its change.
        total = (stats["share"] * stats["dq"].abs()).sum()
        assert torch.allclose(total, (now - previous).abs().sum(), rtol=1e-4)
    collector.shutdown()
    table = learner.q_table.table
    assert torch.isfinite(table).all() and (table != before).sum() > 50
    assert isinstance(learner, TabularLearner)


def test_the_collector_example_trains_tabular_and_neural_dcm():
    """docs/examples/torchrl_collector.py: TorchRL's Collector drives both learners; each
    greedy policy ends far above the untrained one (seeds 0-5 of the tabular one: 65-201
    captures per 1000 steps, seeds 0-3 of the neural one: 235-236, untrained 0.4-14 when this
    was written; seed 0 since evaluations end their episodes after 100 steps: 213, 236 and 1;
    the bounds leave a margin)."""
    import sys

    from helpers import ROOT

    examples = ROOT / "docs" / "examples"
    sys.path.insert(0, str(examples))
    try:
        import torchrl_collector as example
    finally:
        sys.path.remove(str(examples))
    tabular = example.train_tabular()
    assert isinstance(tabular, TabularLearner)
    assert example.greedy_captures(tabular, "index") > 100  # seed 0: 213
    neural = example.train_neural()
    assert isinstance(neural, NeuralLearner) and len(neural.buffer) == 16 * 20 * 25
    assert example.greedy_captures(neural, "features") > 100
    untrained = example.train_neural(batches=0)
    assert example.greedy_captures(untrained, "features") < 50


# ---------------------------------------------------------------------------- network learners
def _neural(
    correlation="uniform",
    *,
    tau=0.02,
    learning_starts=256,
    batch_size=128,
    seed=1,
    hard=0,
    decay=700,
):
    env = MovingTargetEnv(n_robots=2, num_envs=16, grid_size=4, max_steps=100, seed=seed)
    torch.manual_seed(seed)
    net = OneHotMLP(2, env.n_states, 4, depth=1, num_cells=64)
    loss = DCMLoss(net, make_correlation(correlation, 2), gamma=0.9, delay_value=True)
    policy = EpsilonGreedyPolicy(1.0, schedule=Schedule(1.0, 0.05, decay), seeds=[seed])
    learner = NeuralLearner(
        net,
        loss,
        policy,
        lr=3e-3,
        batch_size=batch_size,
        learning_starts=learning_starts,
        tau=tau,
        hard_update_interval=hard,
    )
    return env, learner


def test_the_neural_target_is_the_tabular_one_for_a_lookup_network():
    """With the network a lookup table (a QTable), the network loss's TD errors, bootstrapped on
    its target parameters (a copy at the start), are the tabular loss's."""
    env = MovingTargetEnv(n_robots=3, num_envs=32, grid_size=3, seed=0)
    g = torch.Generator().manual_seed(0)
    values = torch.randn(3, env.n_states, 4, generator=g)
    tables = [QTable(3, env.n_states, 4) for _ in range(2)]
    for table in tables:
        table.table.data.copy_(values)
    f = make_correlation("self", 3, self_weight=0.6)
    tabular = DCMLoss(tables[0], f, gamma=0.9, waiting="excluded")
    neural = DCMLoss(tables[1], f, gamma=0.9, waiting="excluded", delay_value=True)
    batch = env.rollout(5).reshape(-1)  # [160] random joint steps
    assert torch.equal(tabular(batch)["td_error"], neural(batch)["td_error"])
    assert torch.equal(tabular(batch)["loss_value"], neural(batch)["loss_value"])
    # The target network is the table's values, not the table itself: changing the online
    # values changes Q(s, a) but not the bootstrap.
    with torch.no_grad():
        tables[1].table.add_(1.0)
    shifted = neural(batch)["td_error"]
    assert torch.allclose(shifted, tabular(batch)["td_error"] - 1.0, atol=1e-5)


def test_target_parameters_move_only_through_the_soft_update():
    env, learner = _neural(tau=0.1, learning_starts=16, batch_size=16)
    loss = learner.loss
    target = loss.target_q_network_params.clone()
    online = loss.q_network_params.detach().clone()
    # An optimiser step alone leaves the target where it was.
    env.reset()
    obs, _ = env.observation()
    batch = tensordict_from_transition(env.step_tensors(torch.zeros_like(obs)), loss.tensor_keys)
    loss(batch)["loss_value"].backward()
    learner.optimizer.step()
    assert (loss.target_q_network_params == target).all()
    assert not (loss.q_network_params.detach() == online).all()
    # update(): Adam steps, each followed by target <- (1 - tau) target + tau online.
    target = loss.target_q_network_params.clone()
    stats = learner.update(batch)
    assert torch.isfinite(stats["loss"])
    expected = target.apply(lambda t, o: 0.9 * t + 0.1 * o, loss.q_network_params.detach())
    assert all(
        torch.allclose(a, b, atol=1e-6)
        for a, b in zip(
            loss.target_q_network_params.values(True, True),
            expected.values(True, True),
            strict=True,
        )
    )


def test_a_hard_update_copies_the_target_every_k_gradient_steps():
    """``q.hard_update_interval=3``: TorchRL's HardUpdate; the target stays for two gradient
    steps and is the online network after the third."""
    env, learner = _neural(learning_starts=16, batch_size=16, hard=3)
    loss = learner.loss
    env.reset()
    obs, _ = env.observation()
    batch = tensordict_from_transition(env.step_tensors(torch.zeros_like(obs)), loss.tensor_keys)
    target = loss.target_q_network_params.clone()
    for _ in range(2):
        learner.update(batch)
        assert (loss.target_q_network_params == target).all()
    learner.update(batch)
    assert (loss.target_q_network_params == loss.q_network_params.detach()).all()
    with pytest.raises(ValueError, match=r"q.hard_update_interval=-1 is not allowed"):
        config("q=mlp", "q.hard_update_interval=-1")


def test_a_network_learns_to_capture_on_a_small_grid():
    """Neural DCM (uniform f) and neural IQL (f = I), trained from a fresh MLP for 400 joint
    steps of 16 envs on a 4 x 4 grid (epsilon 1 -> 0.05 over 250 steps, learning from step
    128): the greedy policy catches the target far more often than the untrained one
    (measured on seeds 1-3: ~3 -> 289-298 per 1000 steps; asserted with a wide margin)."""
    for correlation in ("uniform", "identity"):
        env, learner = _neural(correlation, learning_starts=128, decay=250)
        evaluation = MovingTargetEnv(n_robots=2, num_envs=16, grid_size=4, max_steps=100, seed=9)
        evaluator = GreedyEvaluator(evaluation, seed=7)

        def captures(evaluator=evaluator, learner=learner):
            return evaluator.evaluate(learner.action_values, 300)[0]["captures_per_1000_steps"]

        before = captures()
        env.reset()
        for k in range(400):
            learner.policy.set_step(k)
            obs, _ = env.observation()
            t = env.step_tensors(learner.policy.sample(learner.action_values(obs)))
            learner.update(t)
            env.reset_finished(t.terminated | t.truncated)
        after = captures()
        assert after > 100 and after > 5 * before, (correlation, before, after)
        assert bool(learner.finite_runs().all())


def test_q_mlp_trains_through_the_trainer_for_every_algorithm_and_env():
    """``python train.py q=mlp ...``: a network learner behind the same trainer (a few steps)."""
    from dcm_torchrl.trainer import Trainer

    for env in ("moving_target", "box_pushing"):
        for algo in ("dcm", "iql", "vdn"):
            overrides = [f"env={env}", f"algo={algo}", "q=mlp", "robots=2", "num_envs=4"]
            if env == "box_pushing":
                overrides.append("algo.beta=null")  # the tuned preset's hysteresis is tabular
            cfg = config(
                *overrides,
                "total_steps=40",
                "log_interval=20",
                "eval_interval=40",
                "eval_steps=20",
                "env.max_steps=30",  # an evaluation plays the episodes it started to the end
                "q.learning_starts=32",
                "q.batch_size=32",
            )
            trainer = Trainer(cfg)
            summary = trainer.train()
            assert isinstance(trainer.learner, NeuralLearner), (env, algo)
            assert summary["completed"] and summary["diverged_at"] is None
            assert "q_network" in trainer.learner.run_state()


def test_q_mlp_refuses_what_it_does_not_do():
    for overrides, message in [
        (["q=mlp", "q.lr=0"], "q.lr=0.0 is not allowed; it must be > 0"),
        (["q=mlp", "q.tau=1.5"], "q.tau=1.5 is not allowed; it must be in (0, 1]"),
        (["q=mlp", "q.batch_size=0"], "q.batch_size=0 is not allowed; it must be >= 1"),
        (["q=mlp", "q.buffer_size=10", "q.batch_size=20"], "q.buffer_size=10 is not allowed"),
        (["q=mlp", "q.activation=swish"], "q.activation='swish' is not allowed; choose one of"),
        (["q=mlp", "compile=true"], "compile=true fuses the tabular step"),
        (["q=mlp", "algo=hysteretic"], "algo.beta=0.1 (hysteresis) is a tabular step size"),
        (["q=mlp", "algo=reference"], "algo=reference is a fixed policy"),
        (["env.encoding=features"], "env.encoding=features is not allowed with q=table"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            config(*overrides)


def test_q_mlp_reads_features_by_default_and_the_index_on_request():
    """``q=mlp`` picks the env's float features; ``env.encoding=index`` gives it the one-hot
    state; a table refuses features however it is built."""
    from dcm_torchrl.config import DCMConfig
    from dcm_torchrl.modules import RobotMLP

    for overrides, encoding, network, width in [
        (["q=mlp"], "features", RobotMLP, 3),
        (["q=mlp", "env.observation=absolute"], "features", RobotMLP, 7),
        (["q=mlp", "env=box_pushing", "algo.beta=null"], "features", RobotMLP, 17),
        (["q=mlp", "env.encoding=index"], "index", OneHotMLP, 362),
        ([], "index", None, None),
    ]:
        cfg = config("robots=2", *overrides)
        assert cfg.env.encoding == encoding, overrides
        env = make_env(cfg.env, n_robots=2, num_envs=2)
        learner = build_learner(cfg.algo, env, seed=0, q=cfg.q)
        if network is None:
            assert isinstance(learner, TabularLearner)
            continue
        assert type(learner.q_network) is network
        assert learner.q_network.mlp.n_agent_inputs == width
    with pytest.raises(ValueError, match=r"env.encoding=features is not allowed with q=table"):
        build_learner(DCMConfig(), MovingTargetEnv(n_robots=2, encoding="features"), seed=0)


def test_a_network_with_the_wrong_output_shape_is_refused(monkeypatch):
    """A user network must map ``[*B, n, ...]`` to ``[*B, n, A]``; anything else is named."""
    from dcm_torchrl.algorithms import Q_FUNCTIONS, QFunction
    from dcm_torchrl.config import MLPQConfig

    monkeypatch.setitem(
        Q_FUNCTIONS, "mlp", QFunction(MLPQConfig, lambda q, env: torch.nn.Linear(3, 5))
    )
    cfg = config("robots=2", "q=mlp")
    env = make_env(cfg.env, n_robots=2, num_envs=2)
    message = r"q=mlp: the network maps observations \(2, 2, 3\) .* to \(2, 2, 5\); it must give"
    with pytest.raises(ValueError, match=message):
        build_learner(cfg.algo, env, seed=0, q=cfg.q)


def test_a_network_of_your_own_trains_through_train_py(tmp_path, train_py):
    """docs/neural.md, "Adding a network": docs/examples/dueling_network.py (one module, one
    config dataclass, one registration) and its YAML, found through hydra.searchpath."""
    import sys

    from helpers import ROOT
    from hydra.core.config_store import ConfigStore

    from dcm_torchrl.algorithms import Q_FUNCTIONS
    from dcm_torchrl.learners import NeuralLearner as Neural

    examples = ROOT / "docs" / "examples"
    sys.path.insert(0, str(examples))
    try:
        import dueling_network
    finally:
        sys.path.remove(str(examples))
    try:
        _train_with_the_example(tmp_path, train_py, examples, dueling_network, Neural)
    finally:  # the registration is global: leave no q=dueling behind for other tests
        Q_FUNCTIONS.pop("dueling", None)
        ConfigStore.instance().repo["q"].pop("dueling_schema.yaml", None)
        sys.modules.pop("dueling_network", None)


def _train_with_the_example(tmp_path, train_py, examples, dueling_network, Neural):
    train_py(
        "q=dueling",
        "q.hidden=16",
        "robots=2",
        "num_envs=4",
        "total_steps=60",
        "log_interval=30",
        "eval_interval=60",
        "eval_steps=20",
        "q.learning_starts=32",
        "q.batch_size=32",
        "progress=false",
        f"hydra.searchpath=[file://{examples / 'conf'}]",
        f"hydra.run.dir={tmp_path}",
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] and summary["config"]["q"]["name"] == "dueling"
    assert summary["config"]["q"]["hidden"] == 16
    state = torch.load(tmp_path / "qtable.pt")["q_network"]
    assert set(state) == {
        f"{m}.{p}" for m in ("body.0", "value", "advantage") for p in ("weight", "bias")
    }
    assert state["body.0.weight"].shape == (16, 3)  # the relative features (d_row, d_col, holding)
    built = build_learner(
        config("robots=2").algo,
        make_env(config("q=mlp").env, n_robots=2, num_envs=2),
        seed=0,
        q=dueling_network.DuelingQConfig(hidden=8),
    )
    assert isinstance(built, Neural) and isinstance(
        built.q_network, dueling_network.DuelingQNetwork
    )
    with pytest.raises(ValueError, match=r"q.hidden=0 is not allowed"):
        dueling_network.DuelingQConfig(hidden=0)


def _stack_computes_as_alone(stack, alone, rows: int, n: int, features: int) -> bool:
    """Whether this machine's BLAS gives a network in the ``RunStack`` (``torch.vmap``: batched
    matrix products) the bits of the network alone (plain ones), forward and backward, on a
    batch of ``rows`` samples. MKL picks its kernels by CPU model: on some the weight gradient
    of a batched product is summed in another order than the product alone (measured: an AMD
    EPYC with AVX2 at ``[64 x 4] x [64 x 64]``, while another AMD EPYC agreed)."""
    import copy

    stack, alone = copy.deepcopy(stack), copy.deepcopy(alone)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(stack.n_runs, rows, n, features, generator=gen)  # [R, rows, n, F]
    out = stack(x)  # [R, rows, n, A]
    weight = torch.randn(out.shape, generator=gen)
    (out * weight).sum().backward()
    for r in range(stack.n_runs):
        net = copy.deepcopy(alone)
        with torch.no_grad():
            for name, value in stack.run_state_dict(r).items():
                net.get_parameter(name).copy_(value)
        mine = net(x[r])
        (mine * weight[r]).sum().backward()
        grads = stack.params.grad[r].flatten_keys(".")
        if not torch.equal(mine, out[r].detach()) or any(
            not torch.equal(p.grad, grads[name]) for name, p in net.named_parameters()
        ):
            return False
    return True


def _close_numbers(a, b) -> bool:
    """Equal structure, ints and strings; floats equal to float32 rounding (NaN equals NaN)."""
    import math

    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close_numbers(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close_numbers(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-6)
    return a == b


@pytest.mark.parametrize("extra", [[], ["env=box_pushing", "algo=vdn", "algo.beta=null"]])
def test_a_network_run_inside_a_batch_of_runs_is_the_run_alone(extra):
    """``runs=3`` trains three networks in one process (a RunStack, one buffer row per step
    holding the three runs, per-run replay streams); each is the run trained alone: weights,
    training curves and greedy evaluations, bit for bit where this machine's batched matrix
    products compute as the products alone (:func:`_stack_computes_as_alone`), and to float32
    rounding (every discrete outcome equal) where they do not."""
    from dcm_torchrl.trainer import Trainer

    common = [
        "q=mlp",
        "robots=2",
        "num_envs=4",
        "total_steps=80",
        "log_interval=20",
        "eval_interval=40",
        "eval_steps=20",
        "env.max_steps=30",  # short episodes: an evaluation plays the ones it started to the end
        "q.learning_starts=32",
        "q.batch_size=32",
        *extra,
    ]
    batched = Trainer(config(*common, "runs=3", "seed=5"))
    alones = [Trainer(config(*common, f"seed={5 + r}")) for r in range(3)]
    exact = _stack_computes_as_alone(
        batched.learner.q_network, alones[0].learner.q_network, 32, 2, alones[0].env.n_features
    )
    batched.train()
    for r, alone in enumerate(alones):
        summary = alone.train()
        a, b = alone.learner.run_state()["q_network"], batched.learner.run_state(r)["q_network"]
        assert set(a) == set(b), r
        if exact:
            assert all(torch.equal(a[k], b[k]) for k in a), r
        else:
            assert all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6) for k in a), r
        for key in ("history", "eval_history", "final"):  # NaN-safe, timings left out
            mine, theirs = (
                json.loads(json.dumps({k: v for k, v in s[key].items() if "per_second" not in k}))
                for s in (summary, batched.summaries[r])
            )
            assert mine == theirs if exact else _close_numbers(mine, theirs), (r, key)


def test_replay_samples_have_the_loss_keys_and_one_row_per_run():
    """The learner's replay buffer: a sample is ``[batch]`` for one run and ``[R, batch]`` for
    R runs, with the loss module's keys; row r holds only run r's transitions and is what run
    r's seed samples alone."""
    from dcm_torchrl.config import DCMConfig, MLPQConfig

    q = MLPQConfig(batch_size=8, learning_starts=10_000)  # store only: no gradient step
    cfg = config("q=mlp", "robots=2")
    batched_env = make_env(cfg.env, n_robots=2, num_envs=3 * 4, seed=5, n_runs=3)
    batched = build_learner(DCMConfig(), batched_env, seed=[5, 6, 7], q=q)
    alone_env = make_env(cfg.env, n_robots=2, num_envs=4, seed=6)
    alone = build_learner(DCMConfig(), alone_env, seed=6, q=q)
    for env, learner in ((batched_env, batched), (alone_env, alone)):
        env.reset()
        for _ in range(5):
            obs, _ = env.observation()
            learner.update(env.step_tensors(torch.zeros(obs.shape[:2], dtype=torch.long)))
    sample, single = batched.buffer.sample(), alone.buffer.sample()
    assert sample.batch_size == (3, 8) and single.batch_size == (8,)
    keys = batched.loss_keys()
    for key in (keys.observation, keys.action, keys.waiting, ("next", keys.observation),
                ("next", keys.reward), ("next", keys.terminated)):  # fmt: skip
        assert key in sample.keys(True) and key in single.keys(True), key
    assert sample[keys.observation].shape == (3, 8, 2, 3)  # [R, batch, n, F]
    # run 1 of the batch (seed 6) samples exactly what seed 6 samples alone
    assert torch.equal(sample[1][keys.observation], single[keys.observation])
    assert torch.equal(sample[1]["next", keys.reward], single["next", keys.reward])


def test_double_q_bootstraps_on_the_target_value_of_the_online_greedy_action():
    """``q.double_q``: ``max_a`` of the next values is ``Q'(s', argmax_a Q(s', a))``."""
    env = MovingTargetEnv(n_robots=2, num_envs=8, grid_size=4, seed=0)
    net = OneHotMLP(2, env.n_states, 4, depth=1, num_cells=16)
    correlation = make_correlation("uniform", 2)
    loss = DCMLoss(net, correlation, gamma=0.9, delay_value=True, double_q=True)
    with torch.no_grad():  # make the target differ from the online network
        for p in loss.target_q_network_params.values(True, True):
            p.add_(torch.randn_like(p))
    obs = env.reset()["agents", "observation"]
    online = net(obs)  # [B, n, A]
    with loss.target_q_network_params.to_module(net):
        target = net(obs)
    greedy = online.argmax(-1, keepdim=True)
    expected = target.gather(-1, greedy).squeeze(-1)  # [B, n]
    assert torch.equal(loss.next_action_values(obs).amax(-1), expected)
    assert not torch.equal(expected, target.amax(-1))  # it is not the plain target max


@pytest.mark.parametrize("algo", ["dcm", "iql", "vdn", "hysteretic"])
def test_the_tabular_step_with_more_samples_than_table_rows_is_the_step_per_sample(algo):
    """With more samples than the table has rows (here 64 against 52), ``act`` does the
    policy's per-row work on the table's rows and the update takes ``V_j`` once per row; both
    must give what the per-sample path gives, bit for bit: the actions, the new table and the
    statistics."""
    import copy

    from dcm_torchrl.trainer import Trainer

    trainer = Trainer(
        config("env=moving_target", "env.grid_size=3", "robots=2", "num_envs=32", f"algo={algo}")
    )
    for _ in range(30):  # a table with values in it, and ties left
        trainer.train_step()
    learner, env = trainer.learner, trainer.env
    table = learner.q_table.flat_rows()
    observation, _ = env.observation()
    assert observation.numel() > table.shape[0]  # the per-row paths are the ones taken

    per_sample = copy.deepcopy(learner)
    action = learner.act(observation)
    assert torch.equal(action, per_sample.policy.sample(per_sample.action_values(observation)))

    t = env.step_tensors(action)
    assert learner.loss.bootstraps_on_max
    per_sample.loss.bootstraps_on_max = False  # the full rows [B, n, A], as any formula gets
    assert learner.update_rule._next_values(t.next_observation).shape[-1] == 1
    stats, expected = learner.step(t), per_sample.step(t)
    assert torch.equal(learner.q_table.table, per_sample.q_table.table)
    for key in ("dq", "share"):
        assert torch.equal(stats[key], expected[key]), key
    assert stats["share"].sum() > 0 and table.abs().sum() > 0


@pytest.mark.parametrize(
    ("overrides", "reads"),
    [
        (("algo=dcm",), False),  # the uniform f
        (("algo=iql",), False),
        (("algo=vdn",), False),
        (("algo=hysteretic",), False),
        (("algo=reference",), False),  # learns nothing
        (("algo=dcm", "algo.correlation=neighbors"), True),  # f from the positions after a step
        (("algo=dcm", "algo.correlation=neighbors", "q=mlp"), True),
    ],
)
def test_the_trainer_asks_for_positions_only_where_its_loss_reads_them(overrides, reads):
    """A moving-target step computes the robots' coordinates only for a dynamic f: its
    transitions carry them then, and are otherwise the same."""
    from dcm_torchrl.trainer import Trainer

    trainer = Trainer(config("robots=3", "num_envs=4", "eval_interval=0", *overrides))
    assert trainer.learner.reads_positions is reads
    t = trainer.train_step()
    assert (t.next_position is not None) is reads
    if reads:  # the positions after the step: before the reset, as the next observation
        observed = trainer.env._encode(
            trainer.env._internal(
                {
                    "position": t.next_position,
                    "target": trainer.env.state["target"],
                    "waiting": t.next_waiting,
                }
            )
        )
        done = t.terminated | t.truncated
        assert torch.equal(observed[~done], t.next_observation[~done])


def test_a_loss_that_does_not_say_gets_the_positions():
    """A user's loss subclass may read ``next_position`` in its own ``td_error``: unless it
    says otherwise it is given them."""

    class MyLoss(DCMLoss.__mro__[1]):  # MultiRobotTDLoss
        def td_error(self, q_taken, next_q, reward, terminated, waiting, next_position=None):
            return reward - q_taken, ~waiting

    loss = MyLoss(QTable(2, 5, 4), gamma=0.9)
    assert loss.reads_positions
    assert not DCMLoss(QTable(2, 5, 4), make_correlation("uniform", 2), gamma=0.9).reads_positions
    assert DCMLoss(QTable(2, 5, 4), make_correlation("neighbors", 2), gamma=0.9).reads_positions
