"""The seam between the training loop and what learns: a :class:`Learner`.

The trainer, the metrics and the evaluation use a learner through these methods and nothing
else: the exploration :attr:`~Learner.policy`, :meth:`~Learner.action_values` for observations,
:meth:`~Learner.update` on a batch of transitions (a TensorDict with the loss module's keys, as
the env writes them and a TorchRL collector or replay buffer returns them) or
:meth:`~Learner.step` on the env's lean :class:`~dcm_torchrl.transition.Transition` (what the
trainer passes, every step, without building a TensorDict), :meth:`~Learner.finite_runs` for the
divergence check, :meth:`~Learner.run_state` for what a run directory keeps and
:meth:`~Learner.training_state` for what a checkpoint keeps. A learner is an ``nn.Module``, so
its ``state_dict`` holds everything it learnt; a training state adds what it needs to go on
learning exactly as it would have (the exploration stream's clock; an optimiser, a replay buffer).

:class:`TabularLearner` is the exact batched tabular step of the paper (eq. 2, see
:mod:`dcm_torchrl.objectives.tabular`); a learner with a network and an optimiser fits the same
methods.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.objectives import HardUpdate, SoftUpdate

from dcm_torchrl.modules import QTable
from dcm_torchrl.modules.exploration import _ActionSelector
from dcm_torchrl.objectives import MultiRobotTDLoss, TabularQUpdate
from dcm_torchrl.ops import take_rows
from dcm_torchrl.rng import CounterRNG, env_keys
from dcm_torchrl.transition import Transition


def tensordict_from_transition(t: Transition, keys) -> TensorDict:
    """The lean :class:`Transition` in TorchRL's layout, under a loss module's keys ``[B]``."""
    B = t.observation.shape[0]
    td = TensorDict(
        {
            keys.observation: t.observation,
            keys.waiting: t.waiting,
            keys.action: t.action,
            "next": {
                keys.observation: t.next_observation,
                keys.waiting: t.next_waiting,
                keys.reward: t.reward.unsqueeze(-1),
                keys.terminated: t.terminated.unsqueeze(-1),
                "truncated": t.truncated.unsqueeze(-1),
            },
        },
        batch_size=[B],
        device=t.observation.device,
    )
    if t.next_position is not None:  # asked for only where the loss reads it
        td.set(("next", keys.position), t.next_position)
    return td


def transition_from_tensordict(batch: TensorDictBase, keys) -> Transition:
    """A batch ``[B]`` of joint transitions in TorchRL's layout as the lean :class:`Transition`.

    ``keys``: a loss module's ``tensor_keys`` (observation, action, waiting, reward, terminated,
    position; ``("next", ...)`` where the loss reads them there). ``truncated`` is read if
    present (it changes nothing in the update; the metrics count it).
    """
    B = batch.batch_size[0]
    nxt = batch.get("next")
    terminated = nxt.get(keys.terminated).reshape(B)
    truncated = nxt.get("truncated", None)
    return Transition(
        observation=batch.get(keys.observation),  # [B, n]
        waiting=batch.get(keys.waiting),  # [B, n]
        action=batch.get(keys.action),  # [B, n]
        reward=nxt.get(keys.reward).squeeze(-1),  # [B, n]
        next_observation=nxt.get(keys.observation),  # [B, n]
        next_waiting=nxt.get(keys.waiting),  # [B, n]
        terminated=terminated,  # [B]
        truncated=torch.zeros_like(terminated) if truncated is None else truncated.reshape(B),
        next_position=nxt.get(keys.position, None),  # [B, n, 2] (dynamic correlations)
    )


class Learner(nn.Module):
    """What the training loop needs of a learner (see the module docstring)."""

    policy: _ActionSelector

    def action_values(self, observation: torch.Tensor) -> torch.Tensor:
        """``Q_i(s_i, .)`` ``[B, n, A]`` for local states ``[B, n]``."""
        raise NotImplementedError

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Exploration actions ``[B, n]`` for local states ``[B, n]``: the policy's sample of
        :meth:`action_values`, as the trainer takes them every step."""
        return self.policy.sample(self.action_values(observation))

    def set_step(self, step: int) -> None:
        """Moves every schedule (exploration; a step size) to training step ``step``."""
        self.policy.set_step(step)

    @property
    def reads_positions(self) -> bool:
        """Whether :meth:`step` reads the transitions' ``next_position`` (a dynamic
        correlation matrix does). The trainer asks the env for the robots' coordinates only
        then. Its ``loss`` says (None, a fixed policy: no); a learner or a loss that does not
        say may read them."""
        if not hasattr(self, "loss"):
            return True
        return self.loss is not None and getattr(self.loss, "reads_positions", True)

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        """Learns from one batched joint step (the lean path: no TensorDict).

        Returns diagnostics as tensors (no host sync): ``dq [B, n]``, the change of each
        sample's value, and ``share [B, n]``, its weight in per-entry statistics.
        """
        raise NotImplementedError

    def update(self, batch: TensorDictBase | Transition) -> dict[str, torch.Tensor]:
        """:meth:`step` on a TensorDict with the loss module's keys (or a :class:`Transition`)."""
        if not isinstance(batch, Transition):
            batch = transition_from_tensordict(batch, self.loss_keys())
        return self.step(batch)

    def loss_keys(self):
        """The TensorDict keys :meth:`update` reads (the loss module's ``tensor_keys``)."""
        raise NotImplementedError

    def finite_runs(self) -> torch.Tensor:
        """``[R]`` bool: whether each independent run's learnt values are all finite."""
        raise NotImplementedError

    def run_state(self, run: int | None = None) -> dict:
        """What a run directory keeps of run ``run`` (None: all runs together)."""
        raise NotImplementedError

    def training_state(self) -> dict:
        """Everything a checkpoint needs to continue bit for bit: the module's ``state_dict``
        (tables, networks, target networks) and the exploration policy's random clock."""
        return {"module": self.state_dict(), "policy": self.policy.clock_state()}

    def load_training_state(self, state: dict) -> None:
        """Restores :meth:`training_state` in place (tensors keep their identity, so a compiled
        step that holds them stays valid)."""
        self.load_state_dict(state["module"])
        self.policy.load_clock_state(state["policy"])


class NoUpdate:
    """The update of a fixed policy: changes nothing, reports no updated entries."""

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        zeros = torch.zeros_like(t.reward)  # [B, n]
        return {"dq": zeros, "share": zeros}


class TabularLearner(Learner):
    """Per-robot Q tables updated by the exact batched tabular step.

    Args:
        q_table: the ``[(R,) n, S, A]`` tables.
        loss: the TD formula (:class:`~dcm_torchrl.objectives.DCMLoss`, ``VDNLoss``), whose
            ``q_network`` is ``q_table``; None for a fixed policy.
        update: the exact step (:class:`~dcm_torchrl.objectives.TabularQUpdate`), or
            :class:`NoUpdate` for a fixed policy (the env's hand-coded reference).
        policy: the exploration policy (Boltzmann or epsilon-greedy).
    """

    def __init__(
        self,
        q_table: QTable,
        loss: MultiRobotTDLoss | None,
        update: TabularQUpdate | NoUpdate,
        policy: _ActionSelector,
    ):
        super().__init__()
        self.q_table = q_table
        self.loss = loss
        self.update_rule = update
        self.policy = policy

    def action_values(self, observation: torch.Tensor) -> torch.Tensor:
        return self.q_table(observation)  # [B, n, A]

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """:meth:`Learner.act`, the same draws; when the batch has more samples than the table
        has rows (16384 environments' robots against 362 states each), the policy's per-row
        work is done on the table's rows instead (:meth:`~dcm_torchrl.modules.exploration.
        _ActionSelector.sample_rows`)."""
        rows = self.q_table.rows(observation)  # [B, n]
        table = self.q_table.flat_rows().detach()  # [R * n * S, A]
        if self.q_table.has_fewer_rows_than(rows):
            return self.policy.sample_rows(table, rows)
        return self.policy.sample(take_rows(table, rows))  # [B, n, A] values sampled

    def set_step(self, step: int) -> None:
        super().set_step(step)
        if hasattr(self.update_rule, "set_step"):
            self.update_rule.set_step(step)

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        return self.update_rule.step(t)

    def loss_keys(self):
        if self.loss is None:
            raise ValueError("a fixed policy (algo=reference) has no loss keys and learns nothing")
        return self.loss.tensor_keys

    def finite_runs(self) -> torch.Tensor:
        tables = self.q_table.run_tables().detach()  # [R, n, S, A]
        # The sum of a run's table is finite iff every entry is (NaN and inf propagate), unless
        # it overflows: that needs entries of about 3e38 / table size (1e34 for the moving
        # target's 8 robots), a divergence in any case. One pass, no mask.
        return tables.flatten(start_dim=1).sum(-1).isfinite()  # [R]

    def run_state(self, run: int | None = None) -> dict:
        """A ``QTable`` state dict: ``[n, S, A]`` for one run, ``[R, n, S, A]`` for all."""
        if self.q_table.table.dim() == 3:  # one shared learner
            return self.q_table.state_dict()
        tables = self.q_table.run_tables()
        return {"table": (tables if run is None else tables[run]).detach().clone()}


class RunSampler(Sampler):
    """Uniform replay indices for each of ``R`` runs, from counter-based streams.

    Why not TorchRL's ``RandomSampler``: it draws from torch's global generator, so a run's
    minibatches would depend on what else runs in the process. Here run ``r``'s indices come
    from a stream keyed by its seed (:mod:`dcm_torchrl.rng`), the same wherever the run sits in
    a batch of runs; its state (the clock) is :meth:`state_dict`, for a checkpoint to keep. For
    ``R > 1`` the storage holds ``[capacity, R]`` (row ``t E + e``: environment ``e`` of every
    run at step ``t``) and a sample is ``[R, batch]``, each row from its own run.
    """

    STREAM = 7001

    def __init__(self, seeds: list[int], device: torch.device | str = "cpu"):
        super().__init__()
        self.n_runs = len(seeds)
        self.rng = CounterRNG(env_keys(seeds, 1, device=device))  # one stream per run
        self._run_column = torch.arange(self.n_runs, device=device).unsqueeze(-1)  # [R, 1]

    def sample(self, storage, batch_size: int):
        rows = self.rng.randint(len(storage), (batch_size,), self.STREAM)  # [R, batch]
        self.rng.advance()
        if self.n_runs == 1:
            return rows[0], {}
        return (rows, self._run_column.expand_as(rows)), {}

    def state_dict(self) -> dict:
        return {"rng": self.rng.get_state()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.rng.set_state(state_dict["rng"])

    def _empty(self):
        pass

    def dumps(self, path):
        torch.save(self.state_dict(), f"{path}/run_sampler.pt")

    def loads(self, path):
        self.load_state_dict(torch.load(f"{path}/run_sampler.pt"))


class NeuralLearner(Learner):
    """A Q network trained by gradient descent on the same TD objective as the table.

    The loss module (built with ``delay_value=True``) bootstraps on TorchRL target parameters,
    ``y_i = R_i + gamma sum_j f(i, j) max_a Q'_j(s'_j, a)``; :meth:`update` stores the batch in a
    replay buffer on the device and, once it holds ``learning_starts`` transitions (per run),
    takes ``updates_per_step`` Adam steps on sampled minibatches, each followed by a
    ``SoftUpdate`` of the target parameters.

    **Runs.** With ``seeds`` of ``R > 1`` runs the network is a
    :class:`~dcm_torchrl.modules.RunStack` of R networks and the env batch is run-major
    (``[R E]``, as the env lays it out). One buffer row holds the R runs' transitions, each run
    samples its own rows (:class:`RunSampler`), the loss is reduced per run and summed, and
    Adam and the soft update are element-wise: R independent learners in one set of tensor
    operations.

    Args:
        q_network: ``[*B, n, ...] -> [*B, n, A]`` (e.g. :class:`~dcm_torchrl.modules.RobotMLP`),
            or a ``RunStack`` of R of them, the loss module's ``q_network``.
        loss: a :class:`~dcm_torchrl.objectives.MultiRobotTDLoss` with ``delay_value=True``.
        policy: the exploration policy.
        seeds: the run seeds (one per run); they key the replay sampling.
        lr, batch_size, buffer_size, learning_starts, updates_per_step, tau,
            hard_update_interval: as named; they come validated from the learner's config
            (sizes count transitions per run).
    """

    def __init__(
        self,
        q_network: nn.Module,
        loss: MultiRobotTDLoss,
        policy: _ActionSelector,
        *,
        seeds: Sequence[int] = (0,),
        lr: float = 1e-3,
        batch_size: int = 256,
        buffer_size: int = 100_000,
        learning_starts: int = 1_000,
        updates_per_step: int = 1,
        tau: float = 0.01,
        hard_update_interval: int = 0,
        device: torch.device | str = "cpu",
    ):
        super().__init__()
        if not loss.delay_value:
            raise ValueError("NeuralLearner needs a loss built with delay_value=True")
        self.n_runs = len(seeds)
        if self.n_runs > 1 and getattr(q_network, "n_runs", None) != self.n_runs:
            raise ValueError(f"{self.n_runs} runs need a RunStack of {self.n_runs} networks")
        self.q_network = q_network
        self.loss = loss
        self.policy = policy
        self.optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
        self.target_updater = (
            HardUpdate(loss, value_network_update_interval=hard_update_interval)
            if hard_update_interval > 0
            else SoftUpdate(loss, tau=tau)
        )
        self.sampler = RunSampler(list(seeds), device=device)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(buffer_size, device=device),
            sampler=self.sampler,
            batch_size=batch_size,
        )
        self.learning_starts = max(int(learning_starts), int(batch_size))
        self.updates_per_step = int(updates_per_step)

    def _by_run(self, x: torch.Tensor) -> torch.Tensor:
        """``[R E, ...]`` -> ``[R, E, ...]`` (a no-op for one run)."""
        return x if self.n_runs == 1 else x.view(self.n_runs, -1, *x.shape[1:])

    def action_values(self, observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            q = self.q_network(self._by_run(observation))  # [*R, E, n, A]
        return q if self.n_runs == 1 else q.flatten(0, 1)  # [B, n, A]

    def loss_keys(self):
        return self.loss.tensor_keys

    def update(self, batch: TensorDictBase | Transition) -> dict[str, torch.Tensor]:
        """Stores ``batch`` ``[B]`` and learns from the buffer; ``loss`` is NaN before it starts.

        ``dq`` and ``share`` are zeros: a network has no per-entry change to report, so the
        trainer's dQ curves are NaN (no updated entries) for a network learner.
        """
        if isinstance(batch, Transition):
            batch = tensordict_from_transition(batch, self.loss_keys())
        batch = batch.exclude("collector", "_reset")
        B, n = batch.get(self.loss_keys().waiting).shape
        if self.n_runs > 1:  # [R E] -> one row per environment index, holding the R runs
            batch = batch.reshape(self.n_runs, -1).transpose(0, 1).contiguous()  # [E, R]
        self.buffer.extend(batch)
        zeros = torch.zeros(B, n, device=batch.device)
        loss = torch.full((), float("nan"), device=batch.device)
        if len(self.buffer) < self.learning_starts:
            return {"dq": zeros, "share": zeros, "loss": loss}
        with torch.enable_grad():  # the trainer's step runs under no_grad (the table needs none)
            for _ in range(self.updates_per_step):
                loss = self.loss(self.buffer.sample())["loss_value"]  # summed over runs
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                self.target_updater.step()
        return {"dq": zeros, "share": zeros, "loss": loss.detach()}

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        return self.update(t)

    def finite_runs(self) -> torch.Tensor:
        R = self.n_runs
        finite = [p.detach().reshape(R, -1).isfinite().all(-1) for p in self.loss.parameters()]
        return torch.stack(finite).all(0)  # [R]

    def training_state(self) -> dict:
        """Adds the optimiser (Adam's moments), the replay buffer (storage, write cursor,
        sampler clock) and a hard target update's counter to the module's state."""
        return {
            **super().training_state(),
            "optimizer": self.optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "target_updater": {"counter": getattr(self.target_updater, "counter", 0)},
        }

    def load_training_state(self, state: dict) -> None:
        super().load_training_state(state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        if hasattr(self.target_updater, "counter"):
            self.target_updater.counter = int(state["target_updater"]["counter"])

    def run_state(self, run: int | None = None) -> dict:
        """The network's ``state_dict`` (run ``run``'s, under the single network's names)."""
        if self.n_runs == 1:
            return {"q_network": self.q_network.state_dict()}
        if run is None:
            return {"q_network": self.q_network.state_dict()}  # stacked: [R, ...] each
        return {"q_network": self.q_network.run_state_dict(run)}
