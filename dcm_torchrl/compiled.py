"""Everything ``compile=true`` needs from the rest of the package, in one place.

``Trainer.joint_step`` is traced by ``torch.compile(fullgraph=True, dynamic=False)`` into one graph
that must never recompile. Eager code is free to keep host-side shortcuts; a graph is not. Every
place where the two differ goes through this module:

- :func:`tracing`: whether the code now runs inside a graph being traced;
- :class:`DeviceCounter`, :class:`DeviceValue`: numbers that change during training (the random
  streams' clock every step, the exploration value along its schedule). In a graph a Python
  number would be baked in as a constant and force a recompilation each time it changes, so the
  truth is a 0-dim device tensor; eager code reads a host mirror instead, at no cost;
- :func:`opaque_when_compiled`: a function that a graph calls as an opaque custom op while eager
  code calls it directly (the duplicate-mean scatter: inductor's CPU scatter-add is several
  times slower than ATen's ``index_add_``, while everything around it fuses well);
- :func:`host_read_is_free`: eager on CPU, reading a tensor's value on the host is no device
  sync and no graph break, so a step may skip work it can see is empty;
- :func:`compile_step`: compiles a step method the same way every time.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def tracing() -> bool:
    """True while ``torch.compile`` traces the calling code."""
    return torch.compiler.is_compiling()


def host_read_is_free(device: torch.device) -> bool:
    """Whether a branch on a tensor's value costs nothing here: eager code on the CPU."""
    return device.type == "cpu" and not tracing()


class DeviceCounter:
    """A step counter that a compiled graph reads and advances, with a host mirror for eager code.

    :meth:`value` is the host int in eager code and the device tensor inside a graph. A graph
    cannot update the mirror (that would be host state in a graph), so it drops it; the next eager
    read restores it with one transfer.
    """

    def __init__(self, value: int, device: torch.device | str):
        self._tensor = torch.tensor(int(value), dtype=torch.int64, device=device)
        self._host: int | None = int(value)

    @property
    def host(self) -> int:
        if self._host is None:
            self._host = int(self._tensor.item())
        return self._host

    def set(self, value: int) -> None:
        self._host = int(value)
        self._tensor = torch.tensor(self._host, dtype=torch.int64, device=self._tensor.device)

    def value(self) -> int | torch.Tensor:
        """The host int (eager) or the 0-dim int64 tensor (in a graph)."""
        return self._tensor if tracing() else self.host

    def advance(self, steps: int = 1) -> None:
        self._tensor.add_(steps)
        if tracing():
            self._host = None
        elif self._host is not None:
            self._host += steps


class DeviceValue:
    """A float that a compiled graph reads as a 0-dim float64 device tensor, set from the host.

    float64, so that it rounds to a float32 operand exactly as a Python float does (and to a
    float64 one not at all). Setting the value it already has writes nothing. ``value_at``
    (a callable step -> float, e.g. a schedule) is what :meth:`set_step` follows; without it
    the value stays where it is set. :class:`RunValues` has the same interface, one value per
    run, so a user reads and moves either without asking which it holds.
    """

    def __init__(self, value: float, device: torch.device | str, value_at=None):
        self.tensor = torch.zeros((), dtype=torch.float64, device=device)
        self.host: float | None = None
        self.value_at = value_at
        self.set(value)

    def set(self, value: float) -> None:
        value = float(value)
        if value != self.host:
            self.host = value
            self.tensor.fill_(value)

    def set_step(self, step: int) -> None:
        if self.value_at is not None:
            self.set(self.value_at(step))

    def rows(self, K: int, trailing: int = 0) -> torch.Tensor:
        """The 0-dim tensor, whatever ``K``: it broadcasts against any batch (and, 0-dim, never
        promotes a float32 operand to float64)."""
        return self.tensor


class RunValues:
    """:class:`DeviceValue` for independent runs that each have their own value (a grid's
    points, :mod:`dcm_torchrl.grid`): ``[R]`` on the device in ``dtype``, set from the host
    once per step from ``values_at[r](step)``, written in place (so a compiled step reads every
    new value without recompiling) and only when a value changed. :meth:`rows` expands it to
    a batch of ``R`` blocks of environments (run-major)."""

    def __init__(self, values_at: list, device, dtype: torch.dtype = torch.float64):
        self.values_at = list(values_at)  # one callable step -> float per run
        self.tensor = torch.zeros(len(self.values_at), dtype=dtype, device=device)  # [R]
        self.host: list[float] | None = None
        self.set_step(0)

    def set_step(self, step: int) -> None:
        values = [float(value_at(step)) for value_at in self.values_at]
        if values != self.host:
            self.host = values
            self.tensor.copy_(torch.tensor(values, dtype=self.tensor.dtype))

    def rows(self, K: int, trailing: int = 0) -> torch.Tensor:
        """``[K]`` (with ``trailing`` dims of 1): each row's run's value."""
        per_row = self.tensor.repeat_interleave(K // self.tensor.numel())  # [K]
        return per_row.view(K, *([1] * trailing))


def opaque_when_compiled(
    name: str, fn: Callable, *, mutates_args: tuple[str, ...], fake: Callable
) -> Callable:
    """``fn`` for eager callers; inside a graph, ``fn`` registered as the custom op ``name``.

    ``fake`` computes the outputs' shapes for the tracer. The op is registered once, when the
    defining module is imported; the namespace (``dcm_torchrl::``) keeps it apart from any other
    library's ops, so the registration is safe as an import-time effect.
    """
    op = torch.library.custom_op(name, fn, mutates_args=mutates_args)
    op.register_fake(fake)

    def call(*args):
        return op(*args) if tracing() else fn(*args)

    call.__doc__ = fn.__doc__
    call.__wrapped__ = fn
    return call


#: Inductor options of every compiled step. ``cpp.vec_isa_ok=False``: scalar C++ on a CPU
#: (GPU kernels are Triton's and ignore it). Inductor vectorises a loop's innermost dim, and
#: here that dim is a robot's 2 coordinates, its 4 actions or the 8 robots of an environment,
#: so a 16-lane AVX-512 loop runs mostly masked lanes: the scalar step is about 1.35x faster
#: at ``B = 16384, n = 8`` (1.15x for 1024 runs of one environment) and compiles in half the
#: time (docs/performance.md). The numbers are the same, which ``tests/test_compile.py``
#: checks bit for bit against the eager step.
COMPILE_OPTIONS = {"cpp.vec_isa_ok": False}


def compile_step(step: Callable, code_owner: Callable) -> Callable:
    """``torch.compile(step, fullgraph=True, dynamic=False)``, with a fresh recompile budget
    and :data:`COMPILE_OPTIONS`.

    Every Trainer shares the code object of its step (``code_owner``, the function behind the
    bound method), and Dynamo allows one code object only 8 compiled versions; resetting this
    code object's cache (``torch._dynamo.reset_code``, a private API without a public
    equivalent in torch 2.13) gives each new Trainer its own budget, so that a sweep of many
    compiled configurations in one process does not hit the limit. It touches nothing but that
    one code object: an older Trainer still in use compiles its version again, once.
    """
    torch._dynamo.reset_code(code_owner.__code__)
    return torch.compile(step, fullgraph=True, dynamic=False, options=COMPILE_OPTIONS)
