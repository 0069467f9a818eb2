"""The native step: the trainer's joint step for the moving target, in one C++ / OpenMP pass.

What it covers is what ``python train.py`` runs by default and what most sweeps vary: the
moving target (index observations, relative or absolute), a tabular learner with DCM's target
and a static correlation of the form ``f = a I + b 11^T`` (DCM's uniform ``1/n``, IQL's ``I``,
a self weight), any waiting mode, Boltzmann exploration (with its schedule), a constant or
scheduled step size, any number of environments and independent runs, on a CPU.
:func:`unsupported` names the first thing outside that; the trainer then warns and takes the
torch step, which stays the reference: ``tests/test_native.py`` compares the two bit for bit.

What stays in torch, because it is per table row (hundreds of rows against a hundred
thousand samples): the policy's partial sums (:meth:`~dcm_torchrl.modules.exploration.
_ActionSelector.cumulative_rows`, the one statement of the exploration formula) and
``max_a Q`` of every row. What the C++ does: everything per environment and per sample
(moving_target_step.cpp).
"""

from __future__ import annotations

import ctypes
import functools
import os

import torch

from dcm_torchrl.envs import MovingTargetEnv, grid
from dcm_torchrl.learners import TabularLearner
from dcm_torchrl.modules.exploration import BoltzmannPolicy
from dcm_torchrl.native.build import NativeUnavailable, load
from dcm_torchrl.objectives import DCMLoss, TabularQUpdate
from dcm_torchrl.objectives.common import WAITING_MODES
from dcm_torchrl.objectives.correlation import StaticCorrelation
from dcm_torchrl.ops import take_rows
from dcm_torchrl.rng import stream_salt

_I64, _F32, _U32 = ctypes.c_int64, ctypes.c_float, ctypes.c_uint32
_P = ctypes.c_void_p
STATE_KEYS = ("cell", "target_cell", "waiting", "step_count")
FLOAT32_MAX = torch.finfo(torch.float32).max


def _fields(kind, *names: str) -> list[tuple[str, type]]:
    return [(name, kind) for name in names]


class _Step(ctypes.Structure):
    """The C ``Step`` struct of moving_target_step.cpp, field for field."""

    _fields_ = [
        *_fields(_I64, "B", "n", "A", "E", "S", "C", "K"),
        *_fields(_I64, "target_choices", "max_steps"),
        *_fields(_P, "cell", "target_cell", "waiting", "step_count", "obs"),
        *_fields(_P, "next_cell", "move_reward", "observation_table"),
        *_fields(_F32, "grab_reward"),
        *_fields(_I64, "target_moves"),
        *_fields(_P, "env_keys", "policy_keys"),
        *_fields(_U32, "move_salt", "spawn_salt", "policy_salt"),
        *_fields(_P, "q", "cum"),
        *_fields(_I64, "cum_per_sample"),
        *_fields(_P, "vmax", "counts"),
        *_fields(_I64, "count_slots"),
        *_fields(_F32, "mix_a", "mix_b"),
        *_fields(_I64, "mix_kind", "waiting_mode"),
        *_fields(_F32, "waiting_reward", "gamma", "alpha", "scale"),
        *_fields(_I64, "has_scale"),
        *_fields(_P, "index", "delta", "weight", "q_old", "q_before"),
        *_fields(_P, "ret", "length", "episode_sums", "dq"),
        *_fields(_I64, "dq_stride", "simd"),
    ]


def _mix_kind(form: tuple[float, float]) -> int:
    """Which branch of :func:`~dcm_torchrl.objectives.correlation.exchangeable_mix` ``(a, b)``
    takes: 1 ``x``, 2 ``a x``, 3 ``b sum``, 4 ``a x + b sum``."""
    a, b = form
    if b == 0.0:
        return 1 if a == 1.0 else 2
    return 3 if a == 0.0 else 4


def unsupported(trainer) -> str | None:
    """Why the native step does not apply to ``trainer`` (a phrase naming the setting), or
    None when it does."""
    env, learner = trainer.env, trainer.learner
    # Exact classes: a subclass may change a rule (a reward, the update) that the C++ restates.
    if type(env) is not MovingTargetEnv:
        return f"the native step is MovingTargetEnv's, not {type(env).__name__}'s (env={env.config.name})"
    if env.encoding != "index":
        return f"the native step reads index observations, not env.encoding={env.encoding}"
    if env.observation_table is None:
        return (
            f"the native step reads the env's observation table, which grids of more than "
            f"{env.OBSERVATION_TABLE_CELLS} cells do not build (env.grid_size={env.grid_size})"
        )
    if env.device.type != "cpu":
        return f"the native step is CPU code, not device={env.device}"
    if type(learner) is not TabularLearner or type(learner.update_rule) is not TabularQUpdate:
        return "the native step is the tabular update of a learning algorithm (q=table)"
    loss, update, policy, table = learner.loss, learner.update_rule, learner.policy, learner.q_table
    if type(loss) is not DCMLoss:
        return f"the native step computes DCM's target (algo=dcm, iql), not {type(loss).__name__}'s"
    if not isinstance(loss.correlation, StaticCorrelation) or loss.correlation.form is None:
        return "the native step mixes with a static f = a I + b 11^T (uniform, identity, self)"
    if not all(isinstance(x, float) for x in (loss.gamma, update.alpha)):
        return "the native step takes one value per key, not a grid's per-run values (grid.*)"
    if update.beta is not None:
        return f"the native step has no hysteresis (algo.beta={update.beta})"
    if type(policy) is not BoltzmannPolicy or not hasattr(policy.value, "host"):
        return "the native step draws Boltzmann actions (algo.exploration=boltzmann)"
    if table.table.numel() >= 2**31:
        return f"the native step indexes a table of under 2^31 entries, not {table.table.numel()}"
    if table.table.dtype != torch.float32:
        return f"the native step is float32 code, not a {table.table.dtype} table"
    numbers = {"env.grab_reward": env.grab_reward, "algo.waiting_reward": loss.waiting_reward}
    for key, value in numbers.items():  # torch refuses them or makes NaN; the C++ would not
        if not abs(value) <= FLOAT32_MAX:
            return f"the native step takes float32 numbers, not {key}={value}"
    most = load().dcm_native_max_robots()
    if env.n_robots > most:
        return f"the native step holds at most {most} robots, not robots={env.n_robots}"
    if not sums_left_to_right(env.n_robots):
        return (
            f"the native step adds the robots' values left to right, and this torch's sum over "
            f"robots={env.n_robots} takes another order (on this CPU it agrees for 1-4 and 8)"
        )
    return None


@functools.cache
def sums_left_to_right(n: int) -> bool:
    """Whether ATen's float32 ``sum(-1)`` and ``mean(-1)`` of a ``[B, n]`` tensor add each row
    left to right, as the native step does (DCM's mix, the metrics' mean return).

    ATen's order depends on ``n`` and on the CPU's vector width (here: left to right for
    ``n <= 4`` and ``n = 8``, not for 5-7 or above 8), so it is checked on this machine, on
    values whose sums round differently in any other order, rather than assumed.
    """
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(4096, n, generator=generator) * torch.logspace(0, 6, n)  # [4096, n]
    total = x[:, 0].clone()
    for j in range(1, n):
        total += x[:, j]
    return torch.equal(x.sum(-1), total) and torch.equal(x.mean(-1), total / n)


def native_step(trainer):
    """``(NativeStep(trainer), None)``, or ``(None, reason)`` when it does not apply here."""
    try:
        reason = unsupported(trainer)
        if reason is None:
            return NativeStep(trainer), None
    except NativeUnavailable as error:
        reason = str(error)
    return None, reason


class NativeStep:
    """``trainer.joint_step()`` for a supported trainer (:func:`unsupported`), one C call.

    It reads and writes the same tensors as the torch step (the env's state and observation,
    the table, the metrics' accumulators, both random clocks), so a checkpoint, an evaluation
    or a torch step can come between any two native steps. It returns nothing: the trainer
    keeps no transition. Unlike the torch step, which makes new state tensors every step, it
    writes the env's state and observation **in place**: clone what you keep of
    ``env.state`` or ``env.observation()`` between steps.
    """

    def __init__(self, trainer):
        self.library = load()
        self.env, self.learner, self.metrics = trainer.env, trainer.learner, trainer.metrics
        env, learner = self.env, self.learner
        B, n, G = env.num_envs, env.n_robots, env.grid_size
        C, lookup = G * G, env.move_lookup
        loss, table = learner.loss, learner.q_table
        self._tables = {
            "next_cell": lookup.next_cell.to(torch.int32).contiguous(),
            "move_reward": env.move_reward.to(torch.float32).contiguous(),
            "observation_table": env.observation_table.to(torch.int32).contiguous(),
        }
        empty = torch.empty
        slots = self.library.dcm_native_threads()  # one count scratch per thread
        self._scratch = {
            "index": empty(B * n, dtype=torch.int32),
            "delta": empty(B * n),
            "weight": empty(B * n, dtype=torch.uint8),
            "q_old": empty(B * n),
            "counts": torch.zeros(slots, table.table.numel()),
        }
        # The table before the step, when copying it is less work than a value per sample.
        entries, samples = table.table.numel(), B * n
        copy_table = table.n_runs < B and entries <= 8 * samples  # shared, small
        self._q_before = empty(entries) if copy_table else None
        form = loss.correlation.form
        s = self._struct = _Step()
        s.B, s.n, s.A, s.E, s.S = B, n, table.n_actions, B // table.n_runs, table.n_states
        s.C, s.K, s.count_slots = C, lookup.n_moves, slots
        # the target's move: one of grid.N_MOVES + 1 (stay included), as MovingTargetEnv draws
        s.target_choices, s.max_steps = grid.N_MOVES + 1, env.max_steps
        s.grab_reward, s.target_moves = env.grab_reward, int(env.target_moves)
        s.mix_a, s.mix_b, s.mix_kind = float(form[0]), float(form[1]), _mix_kind(form)
        s.waiting_mode = WAITING_MODES.index(loss.waiting)  # the C++'s 0, 1, 2
        s.waiting_reward = loss.waiting_reward
        s.gamma, s.alpha = loss.gamma, learner.update_rule.alpha
        s.simd = simd_bits()  # at most this wide: the C++ takes only what the CPU has
        for name, tensor in (*self._tables.items(), *self._scratch.items()):
            setattr(s, name, tensor.data_ptr())
        self._owned: dict[str, torch.Tensor] = {}
        #: How the last step's environment loop walked: "avx512" (sixteen samples at a time),
        #: "avx2" (eight) or "robot" (one robot after another); None before the first step.
        #: (The statistics take the widest vectors allowed wherever the CPU has them, and the
        #: mean rule AVX-512's.)
        self.walk: str | None = None
        self._obs: torch.Tensor | None = None

    def _own_state(self) -> dict[str, torch.Tensor]:
        """The env's state, as tensors of this step's own that it writes in place.

        A reset, a torch step or a loaded checkpoint replaces the env's tensors, and a torch
        step's transition still refers to the ones it returned; so each new tensor is copied
        once (contiguous) before the first write, and no tensor of anyone else's is changed.
        """
        env = self.env
        state = env._state
        for key in STATE_KEYS:
            if self._owned.get(key) is not state[key]:
                state[key] = self._owned[key] = state[key].clone(
                    memory_format=torch.contiguous_format
                )
        if self._obs is not env._obs or env._obs is None:
            env._obs = self._obs = env._current_observation().clone(
                memory_format=torch.contiguous_format
            )
        return state

    def __call__(self) -> None:
        env, learner, metrics, s = self.env, self.learner, self.metrics, self._struct
        state = self._own_state()
        # The policy's keys for this batch (an act on another batch size re-sizes them).
        policy_rng = learner.policy.generator_for(env.num_envs)
        if env.rng.keys.numel() != env.num_envs:
            raise RuntimeError(f"the env has {env.rng.keys.numel()} keys for {env.num_envs} envs")
        # What depends only on a row, once per table row when the batch has more samples than
        # the table has rows (TabularLearner.act's rule), else once per sample's row.
        table = learner.q_table.flat_rows().detach()  # [R n S, A]
        per_row = learner.q_table.has_fewer_rows_than(env._obs)  # (only its size is read)
        rows = table if per_row else take_rows(table, learner.q_table.rows(env._obs))
        cum = learner.policy.cumulative_rows(rows)
        cum = cum.contiguous()  # held until the call returns, as every tensor passed
        vmax = table.amax(-1) if per_row else None  # [R n S]; else each row's max in the C++
        s.cum_per_sample = int(not per_row)
        scale = learner.update_rule._scale
        s.has_scale, s.scale = (0, 1.0) if scale is None else (1, scale.host)
        env_clock, policy_clock = env.rng.counter, policy_rng.counter
        s.move_salt = stream_salt(env_clock, env.STREAM_TARGET_MOVE)
        s.spawn_salt = stream_salt(env_clock + 1, env.STREAM_SPAWN)  # restarts: after advance
        s.policy_salt = stream_salt(policy_clock, 0)
        for name, tensor in (
            ("cell", state["cell"]),
            ("target_cell", state["target_cell"]),
            ("waiting", state["waiting"]),
            ("step_count", state["step_count"]),
            ("obs", env._obs),
            ("env_keys", env.rng.keys),
            ("policy_keys", policy_rng.keys),
            ("q", learner.q_table.table),
            ("cum", cum),
            ("ret", metrics._return),
            ("length", metrics._length),
            ("episode_sums", metrics._episode_sums),
            ("dq", metrics._dq),
        ):
            setattr(s, name, tensor.data_ptr())
        s.vmax = None if vmax is None else vmax.data_ptr()
        if self._q_before is not None:
            self._q_before.copy_(learner.q_table.table.detach().view(-1))
        s.q_before = None if self._q_before is None else self._q_before.data_ptr()
        s.dq_stride = metrics._dq[0].numel()
        self.walk = WALKS[self.library.dcm_native_moving_target_step(ctypes.byref(s))]
        env.rng.advance()
        policy_rng.advance()


#: ``DCM_TORCHRL_NATIVE_SIMD``'s values: the widest vectors, in bits, the native step may take.
SIMD_BITS = {"avx512": 512, "avx2": 256, "0": 0}
#: The walk of each width the C++ returns.
WALKS = {512: "avx512", 256: "avx2", 0: "robot"}


def simd_bits() -> int:
    """The widest vectors the native step may take, where the CPU has them:
    ``DCM_TORCHRL_NATIVE_SIMD`` is ``avx512`` (the default: the widest there is), ``avx2``, or
    ``0`` (robot by robot). Every walk gives the same bits; this is for comparing them."""
    value = os.environ.get("DCM_TORCHRL_NATIVE_SIMD", "avx512")
    if value not in SIMD_BITS:
        raise ValueError(f"DCM_TORCHRL_NATIVE_SIMD={value!r}: expected one of {list(SIMD_BITS)}")
    return SIMD_BITS[value]
