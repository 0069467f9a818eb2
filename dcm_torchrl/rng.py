"""Counter-based random numbers: a draw is a pure function of (key, counter, stream, element).

Why not ``torch.Generator``: a generator is one sequential stream, so what environment ``b``
draws depends on how many environments share it. Independent runs batched side by side must draw
exactly what they would draw alone, so every environment here owns a 32-bit **key** (derived from
its run's seed and its index within the run, never from its position in the batch), and a draw
hashes ``(key, counter, stream, element)`` with a small integer mix. The state is just tensors and
ints (keys, a counter), which makes it trivial to checkpoint and to move between devices.

The mix is ``lowbias32`` (Chris Wellons' hash prospector; bias ~0.17), computed in int32
tensors (:func:`mix32_bits`), whose multiplies wrap modulo ``2**32`` as the unsigned hash needs,
with the right shifts masked to make them logical: 4-byte lanes, and shifts a CPU vectorises
(AVX2 has no 64-bit arithmetic shift; done in int64, the shifts were a quarter of acting).
:func:`mix32` is the same mix for int64 tensors holding 32-bit values (keys, salts).
Uniform floats take the top 24 bits; integers in ``[0, k)`` use ``(u * k) >> 32`` (Lemire's
multiply-shift, bias < k / 2**32).

A small draw (at most :data:`HOST_DRAW_LIMIT` numbers, eager on a CPU) is hashed in Python ints
by :func:`mix32_int` and handed over as one tensor: the same bits (a test checks), in a quarter
to two thirds of the time. A torch op on a few elements costs microseconds of dispatch whatever
its size, and a draw is a dozen of them; with the default 16 environments, draws were a fifth of
a training run.
"""

from __future__ import annotations

import torch

from dcm_torchrl.compiled import DeviceCounter, host_read_is_free

MASK32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9  # 2**32 / phi, odd: spreads consecutive element indices
_M1, _M2 = 0x7FEB352D, 0x846CA68B  # lowbias32 multipliers
#: Draws of at most this many numbers are hashed on the host (eager on a CPU). Measured on the
#: 2-core CPU of docs/performance.md's seventh round: 8 numbers 47 us, 16 55 us, 64 117 us on
#: the host, about 180 us in tensors at any of these sizes; at 128 the host is no faster.
HOST_DRAW_LIMIT = 64


def mix32(x: torch.Tensor) -> torch.Tensor:
    """``lowbias32`` of the low 32 bits of an int64 tensor; int64 values in ``[0, 2**32)``
    (:func:`mix32_bits` in int32 lanes: the one statement of the formula)."""
    return mix32_bits(int32_bits(x)).long() & MASK32


def _signed32(x: int) -> int:
    """The int32 with the bits of ``x``'s low 32 bits."""
    x &= MASK32
    return x - (1 << 32) if x >> 31 else x


def int32_bits(x: torch.Tensor) -> torch.Tensor:
    """The low 32 bits of an int64 tensor as int32 bit patterns (:func:`_signed32` elementwise;
    the subtraction keeps the cast in range, so it wraps nowhere)."""
    x = x & MASK32
    return (x - ((x >> 31) << 32)).to(torch.int32)


_M1_I32, _M2_I32, _GOLDEN_I32 = _signed32(_M1), _signed32(_M2), _signed32(_GOLDEN)


def mix32_bits(x: torch.Tensor) -> torch.Tensor:
    """``lowbias32`` on int32 tensors: ``x`` and the result hold 32-bit patterns (an int32
    read as unsigned).

    int32 multiplies wrap modulo ``2**32`` on every backend torch has (the tests check the
    result against a plain-Python ``lowbias32``); ``>>`` is arithmetic on a signed type, so
    each shift is masked to the bits a logical shift keeps. In place on its own copy (the first
    xor): a large batch's temporaries are fresh pages on a CPU, so few allocations matter.
    """
    x = x ^ ((x >> 16) & 0xFFFF)
    x.mul_(_M1_I32)
    x ^= (x >> 15) & 0x1FFFF
    x.mul_(_M2_I32)
    x ^= (x >> 16) & 0xFFFF
    return x


def mix32_int(x: int) -> int:
    """:func:`mix32` on a Python int (for scalars: seeds, counters, stream ids)."""
    x &= MASK32
    x ^= x >> 16
    x = (x * _M1) & MASK32
    x ^= x >> 15
    x = (x * _M2) & MASK32
    return x ^ (x >> 16)


def seed_key(seed: int) -> int:
    """A 32-bit key from an arbitrary Python int seed (all its bits count)."""
    key, seed = 0, int(seed)
    sign = seed < 0
    seed = abs(seed)
    while True:
        key = mix32_int(key ^ (seed & MASK32) ^ (0x5BD1E995 if sign else 0))
        seed >>= 32
        if seed == 0:
            return key


def run_seeds(seed: int, runs: int) -> list[int]:
    """The seeds of ``runs`` independent runs started from ``seed``: ``seed, seed + 1, ...``."""
    return [int(seed) + r for r in range(runs)]


def env_keys(
    seeds: list[int], per_run: int, offset: int = 0, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Keys ``[R * per_run]`` for ``per_run`` environments of each run seed, run-major.

    Environment ``e`` of the run with seed ``s`` gets ``mix(mix(s + offset) + e)``: the same key
    wherever that run sits in a batch.
    """
    run = torch.tensor([seed_key(s + offset) for s in seeds], dtype=torch.int64, device=device)
    index = torch.arange(per_run, dtype=torch.int64, device=device)
    return mix32(mix32(run.unsqueeze(-1) + index * _GOLDEN)).reshape(-1)  # [R * per_run]


def stream_salt(counter, stream: int):
    """The 32-bit salt of ``(counter, stream)`` that every key of a draw is xored with: a Python
    int for an int counter (eager code, the native step), a 0-dim tensor for the clock tensor
    (inside a graph)."""
    mix = mix32 if isinstance(counter, torch.Tensor) else mix32_int
    return mix(mix(counter & MASK32) + (counter >> 32) + stream * _GOLDEN)


class CounterRNG:
    """Counter-based random streams for ``K`` keys (environments), as plain tensors.

    ``bits(shape, stream)`` returns ``[K, *shape]`` 32-bit values for the current :attr:`counter`
    and advances nothing; :meth:`advance` moves every key's counter on by one. Callers that draw
    several things per step give each its own ``stream`` id, so nothing is reused.

    Args:
        keys: ``[K]`` int64 in ``[0, 2**32)`` (see :func:`env_keys`).
        counter: the starting counter (a Python int; all keys share it because a batch of
            environments steps in lockstep).
    """

    def __init__(self, keys: torch.Tensor, counter: int = 0):
        self.keys = keys  # [K]
        # A device tensor with a host mirror, so that a compiled step advances it in its graph
        # (see dcm_torchrl.compiled).
        self.clock = DeviceCounter(counter, keys.device)

    @property
    def keys(self) -> torch.Tensor:
        """``[K]`` int64 in ``[0, 2**32)``; assign a new tensor to change them (not in place)."""
        return self._keys

    @keys.setter
    def keys(self, keys: torch.Tensor) -> None:
        self._keys = keys  # [K] int64
        # The same 32 bits as int32, once: a draw then starts with one xor, not a conversion
        # (five ops, which at a few environments cost as much as the hash itself).
        self._keys32 = int32_bits(keys)  # [K] int32

    @property
    def counter(self) -> int:
        return self.clock.host

    @counter.setter
    def counter(self, value: int) -> None:
        self.clock.set(value)

    @property
    def device(self) -> torch.device:
        return self.keys.device

    def advance(self, steps: int = 1) -> None:
        self.clock.advance(steps)

    def _salt(self, stream: int, counter: int | None):
        """The salt of ``(counter, stream)``, the clock's when ``counter`` is None: a host int
        in eager code, a 0-dim tensor inside a graph (see :func:`stream_salt`)."""
        return stream_salt(self.clock.value() if counter is None else int(counter), stream)

    def _base(self, stream: int, counter: int | None, rows=None) -> torch.Tensor:
        """Per-key offset of (key, counter, stream), ``[K, 1]`` int32 (``[len(rows), 1]``:
        those keys), the 32 bits of ``key ^ salt``.

        Keys are already mixed and, in eager code, the salt is mixed on the host, so one xor
        suffices here; the single mix per element in :meth:`bits` then decorrelates everything
        (halving the integer ops per draw, which dominate the cost of a draw in eager mode).
        """
        salt = self._salt(stream, counter)  # the low 32 bits of key ^ salt: key32 ^ salt32
        salt = _signed32(salt) if isinstance(salt, int) else int32_bits(salt)
        keys = self._keys32 if rows is None else self._keys32.index_select(0, rows)
        return (keys ^ salt).unsqueeze(-1)  # [K, 1]

    def bits32(self, shape, stream: int = 0, counter: int | None = None, rows=None) -> torch.Tensor:
        """The draws of :meth:`bits` as int32 bit patterns ``[K, *shape]`` (``bits`` is
        ``bits32(...).long() & MASK32``): what :meth:`uniform` reads, with no int64 pass."""
        shape = tuple(shape)
        size = 1
        for s in shape:
            size *= s
        drawn = size * (self._keys.numel() if rows is None else rows.numel())
        if host_read_is_free(self.device) and drawn <= HOST_DRAW_LIMIT:
            return self._host_bits32(shape, size, stream, counter, rows)
        element = torch.arange(size, dtype=torch.int32, device=self.device)
        element.mul_(_GOLDEN_I32)  # [E] index * golden, modulo 2**32
        return mix32_bits(self._base(stream, counter, rows) + element).view(-1, *shape)

    def _host_bits32(self, shape, size: int, stream: int, counter, rows) -> torch.Tensor:
        """:meth:`bits32` of a small draw, hashed in Python ints (see the module docstring):
        ``mix32((key ^ salt) + element * golden)``, as the tensor path computes it."""
        salt = self._salt(stream, counter)  # a host int: never called inside a graph
        keys = (self._keys if rows is None else self._keys.index_select(0, rows)).tolist()
        steps = [e * _GOLDEN for e in range(size)]
        drawn = [_signed32(mix32_int((key ^ salt) + step)) for key in keys for step in steps]
        return torch.tensor(drawn, dtype=torch.int32, device=self.device).view(-1, *shape)

    def bits(self, shape, stream: int = 0, counter: int | None = None, rows=None) -> torch.Tensor:
        """Uniform 32-bit integers ``[K, *shape]`` (int64) for ``(counter, stream)``.

        ``rows`` (``[k]`` int64 indices of keys): only those keys' draws, ``[k, *shape]``,
        equal to ``bits(shape, stream, counter)[rows]`` (a draw depends on its key, not on
        which other keys draw with it): what a partial reset draws for the few environments
        that restart.
        """
        return self.bits32(shape, stream, counter, rows).long() & MASK32  # [K, *shape]

    def uniform(self, shape, stream: int = 0, counter: int | None = None, rows=None):
        """Floats in the open interval ``(0, 1)``, ``[K, *shape]`` float32."""
        top = ((self.bits32(shape, stream, counter, rows) >> 8) & 0xFFFFFF).float()  # 24 bits
        return top.add_(0.5).mul_(1.0 / (1 << 24))

    def randint(self, high, shape, stream: int = 0, counter: int | None = None, rows=None):
        """Integers in ``[0, high)``, ``[K, *shape]`` int64 (``high``: int or broadcastable)."""
        return (self.bits(shape, stream, counter, rows) * high) >> 32

    # ------------------------------------------------------------------ checkpointing
    def get_state(self) -> dict:
        return {"keys": self.keys.clone(), "counter": self.counter}

    def set_state(self, state: dict) -> None:
        self.keys = state["keys"].to(self.device)
        self.counter = int(state["counter"])
