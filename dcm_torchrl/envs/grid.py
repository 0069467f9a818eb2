"""Grid mechanics shared by every forage task: moves, walls, cell indexing.

Both forage tasks of the paper live on a discrete grid where a robot moves up, down, left or
right and stays in place when the move would leave the grid or enter a wall. Keeping that rule
in one function means the two environments cannot drift apart, and every function here works on
arbitrary leading batch dimensions, so one call moves every robot of every environment at once.

Coordinates are ``(row, col)`` with row 0 at the top; a cell's flat index is ``row * width + col``.
"""

from __future__ import annotations

import torch

from dcm_torchrl.ops import take_rows

#: Action meanings, in action-index order.
ACTION_NAMES = ("up", "down", "left", "right")
N_MOVES = len(ACTION_NAMES)

# (d_row, d_col) per action; index N_MOVES is "stay", used by the moving target.
_DELTAS = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))
#: The index of "stay" in the move table of :func:`deltas` (never blocked).
STAY = N_MOVES


def deltas(device: torch.device | str | None = None) -> torch.Tensor:
    """The move table ``[N_MOVES + 1, 2]`` (up, down, left, right, stay)."""
    return torch.tensor(_DELTAS, dtype=torch.int64, device=device)


def move(
    position: torch.Tensor,
    action: torch.Tensor,
    move_table: torch.Tensor,
    height: int,
    width: int,
    walls: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Applies one move per entity; blocked moves leave the entity where it was.

    Args:
        position: ``[*B, 2]`` int64 cells.
        action: ``[*B]`` int64 indices into ``move_table``.
        move_table: ``[K, 2]`` int64 deltas, from :func:`deltas`.
        height, width: grid size.
        walls: optional ``[height * width]`` bool, True where a wall stands.

    Returns:
        ``(new_position [*B, 2], blocked [*B])``: ``blocked`` is True where the move would have
        left the grid or entered a wall (a "stay" is never blocked).
    """
    candidate = position + take_rows(move_table, action)  # [*B, 2]
    row, col = candidate.unbind(-1)
    blocked = (row < 0) | (row >= height) | (col < 0) | (col >= width)
    if walls is not None:
        # Clamp first so that off-grid candidates index a valid cell; they are blocked anyway.
        flat = row.clamp(0, height - 1) * width + col.clamp(0, width - 1)
        blocked = blocked | walls[flat]
    # The condition stacked to [*B, 2], not broadcast from [*B, 1]: a broadcast last dim of 2
    # makes the CPU kernel loop two elements at a time (about twice the cost of both ops).
    return torch.where(torch.stack((blocked, blocked), -1), position, candidate), blocked


class MoveLookup:
    """:func:`move` for positions on the grid, by table lookup: the same new positions and
    blocked flags, read from a table of every ``(frozen, cell, move)`` built once by
    :func:`move`.

    Why: one move of ``[B, n, 2]`` positions is then one key and a gather per output, instead
    of about ten passes of coordinate arithmetic, compares and selects (at ``B = 16384, n = 8``
    on this CPU the move alone goes from 1.2 ms to 0.5 ms). Built by :func:`move` itself, it
    cannot disagree with it about any cell.

    :meth:`key` names an entry, of a flat cell and a move; the tables :attr:`next_position`
    ``[2 C K, 2]``, :attr:`next_cell` ``[2 C K]`` and :attr:`blocked` ``[2 C K]`` are read at
    it (a task may build its own tables of the same keys, such as each entry's reward). A task
    that keeps its entities as flat cells (the moving target) never needs their coordinates
    to move them. The second half of each table is for **frozen** entities (a robot holding
    the target): every move stays and none is blocked, so that freezing costs no pass of its
    own.
    """

    def __init__(
        self,
        height: int,
        width: int,
        move_table: torch.Tensor,
        walls: torch.Tensor | None = None,
    ):
        C, K, dev = height * width, move_table.shape[0], move_table.device
        self.width, self.n_moves, self.n_cells = width, K, C
        cells = cell_position(torch.arange(C, device=dev), width)  # [C, 2]
        every = cells.repeat_interleave(K, 0)  # [C * K, 2] cell-major
        moves = torch.arange(K, device=dev).repeat(C)  # [C * K]
        moved, blocked = move(every, moves, move_table, height, width, walls)
        self.next_position = torch.cat((moved, every))  # [2 C K, 2]
        self.blocked = torch.cat((blocked, torch.zeros_like(blocked)))  # [2 C K]
        self.next_cell = cell_index(self.next_position, width)  # [2 C K]

    def key(
        self, cell: torch.Tensor, action: torch.Tensor, frozen: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The entry ``[*B]`` of flat cell ``cell [*B]`` (see :func:`cell_index`) moving by
        ``action [*B]``, of the frozen half where ``frozen [*B]`` is True."""
        if cell.shape != action.shape:  # e.g. [*B, 2] coordinates (metadata: free anywhere)
            raise ValueError(
                f"MoveLookup.key takes flat cells shaped like the actions {tuple(action.shape)}, "
                f"got {tuple(cell.shape)} (grid.cell_index turns positions into cells)"
            )
        key = torch.add(action, cell, alpha=self.n_moves)  # [*B]
        if frozen is not None:
            key.add_(frozen, alpha=self.n_cells * self.n_moves)
        return key

    def __call__(
        self, position: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``move(position, action, ...)``: ``(new_position [*B, 2], blocked [*B])``."""
        key = self.key(cell_index(position, self.width), action)
        return take_rows(self.next_position, key), take_rows(self.blocked, key)


def cell_index(position: torch.Tensor, width: int) -> torch.Tensor:
    """Flat cell index ``[*B]`` of ``[*B, 2]`` positions."""
    return position[..., 0] * width + position[..., 1]


def cell_position(index: torch.Tensor, width: int) -> torch.Tensor:
    """Inverse of :func:`cell_index`: ``[*B]`` flat indices to ``[*B, 2]`` positions."""
    return torch.stack((index // width, index % width), dim=-1)


def same_cell(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """True where two broadcastable ``[..., 2]`` position tensors name the same cell.

    Per coordinate (``[...]`` passes), not ``(a == b).all(-1)``: see :func:`move`."""
    return (a[..., 0] == b[..., 0]) & (a[..., 1] == b[..., 1])


def bfs_distances(walls: torch.Tensor, height: int, width: int, source: int) -> torch.Tensor:
    """Shortest number of moves from cell ``source`` to every cell, ``[height * width]`` int64.

    Walls and unreachable cells get -1. Moves are the four of :data:`ACTION_NAMES`; the graph is
    undirected, so this is also the distance *to* ``source``. Runs once per map, not per step.
    """
    from collections import deque

    blocked = walls.tolist()
    dist = [-1] * (height * width)
    if blocked[source]:
        return torch.tensor(dist)
    dist[source] = 0
    queue = deque([source])
    while queue:
        cell = queue.popleft()
        row, col = divmod(cell, width)
        for d_row, d_col in _DELTAS[:N_MOVES]:
            r, c = row + d_row, col + d_col
            if 0 <= r < height and 0 <= c < width:
                nxt = r * width + c
                if not blocked[nxt] and dist[nxt] < 0:
                    dist[nxt] = dist[cell] + 1
                    queue.append(nxt)
    return torch.tensor(dist, dtype=torch.int64)
