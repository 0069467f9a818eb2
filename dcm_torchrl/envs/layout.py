"""ASCII grid maps: ``#`` wall, ``S`` start, ``E`` exit, ``.`` free.

A map is drawn as text so that users can design their own in a config file::

    layout: |
      S...
      .#..
      ...E

Rows are stripped of surrounding whitespace; blank lines are ignored. :func:`parse_layout`
validates the drawing and fails with a message that says what is wrong and where.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dcm_torchrl.envs import grid

WALL, START, EXIT, FREE = "#", "S", "E", "."
ALLOWED = {WALL, START, EXIT, FREE}


@dataclass(frozen=True)
class GridMap:
    height: int
    width: int
    walls: torch.Tensor  # [H * W] bool
    start: int  # flat cell index of S
    exit: int  # flat cell index of E

    def render(self, marks: dict[int, str] | None = None) -> str:
        """The map as text, with optional extra marks (e.g. ``{box_cell: "B"}``)."""
        marks = marks or {}
        rows = []
        for r in range(self.height):
            row = []
            for c in range(self.width):
                i = r * self.width + c
                row.append(
                    marks.get(i)
                    or (
                        START
                        if i == self.start
                        else EXIT
                        if i == self.exit
                        else WALL
                        if self.walls[i]
                        else FREE
                    )
                )
            rows.append("".join(row))
        return "\n".join(rows)


def parse_layout(text: str) -> GridMap:
    rows = [line.strip() for line in text.strip().splitlines() if line.strip()]
    if not rows:
        raise ValueError(
            "layout is empty; draw the map with '#' wall, 'S' start, 'E' exit, '.' free"
        )
    width = len(rows[0])
    for r, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(
                f"layout row {r} has {len(row)} cells, row 0 has {width}: every row must be as wide"
            )
        bad = set(row) - ALLOWED
        if bad:
            raise ValueError(
                f"layout row {r} has {sorted(bad)}; allowed are '#' wall, 'S' start, 'E' exit, '.' free"
            )
    cells = "".join(rows)
    for mark, name in ((START, "start"), (EXIT, "exit")):
        count = cells.count(mark)
        if count != 1:
            raise ValueError(f"layout must have exactly one '{mark}' ({name}), found {count}")
    height = len(rows)
    walls = torch.tensor([ch == WALL for ch in cells])
    return GridMap(height, width, walls, cells.index(START), cells.index(EXIT))


def box_candidates(m: GridMap) -> torch.Tensor:
    """Cells where a box may stand: free, not S or E, reachable from S, able to reach E."""
    from_start = grid.bfs_distances(m.walls, m.height, m.width, m.start)
    to_exit = grid.bfs_distances(m.walls, m.height, m.width, m.exit)
    ok = (from_start >= 0) & (to_exit >= 0)
    ok[m.start] = ok[m.exit] = False
    cells = ok.nonzero().squeeze(-1)
    if cells.numel() == 0:
        raise ValueError(
            "layout has no cell for the box: none is free, reachable from 'S' and connected to 'E'"
        )
    return cells
