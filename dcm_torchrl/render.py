"""Pictures of grid worlds (PNG via matplotlib): maps for the docs, frames for future GIFs."""

from __future__ import annotations

from pathlib import Path

from dcm_torchrl.figures import new_figure, save_figure


def draw_frame(ax, env, env_index: int = 0, title: str = "") -> None:
    """Draws environment ``env_index`` of a grid env on a matplotlib axis.

    Walls are black, ``S``/``E`` are labelled (box pushing), the box / target is a square,
    robots are numbered circles. Coordinates: row 0 at the top, as in the env.
    """
    import matplotlib.patches as patches

    H, W = env.height, env.width
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_aspect("equal")
    ax.set_xticks(range(W + 1))
    ax.set_yticks(range(H + 1))
    ax.grid(color="0.8", linewidth=0.6)
    ax.tick_params(labelbottom=False, labelleft=False, length=0)
    walls = getattr(env, "walls", None)
    if walls is not None:
        for cell in walls.nonzero().flatten().tolist():
            r, c = divmod(cell, W)
            ax.add_patch(patches.Rectangle((c, r), 1, 1, color="black"))
    game_map = getattr(env, "map", None)
    if game_map is not None:
        for cell, label, color in (
            (game_map.start, "S", "tab:green"),
            (game_map.exit, "E", "tab:red"),
        ):
            r, c = divmod(cell, W)
            ax.add_patch(patches.Rectangle((c, r), 1, 1, color=color, alpha=0.35))
            ax.text(c + 0.5, r + 0.5, label, ha="center", va="center", fontsize=11, weight="bold")
    state = env.state
    item = state.get("box", state.get("target"))
    if item is not None:
        r, c = item[env_index].tolist()
        ax.add_patch(patches.Rectangle((c + 0.15, r + 0.15), 0.7, 0.7, color="tab:brown"))
    for i, (r, c) in enumerate(state["position"][env_index].tolist()):
        ax.add_patch(patches.Circle((c + 0.5, r + 0.5), 0.28, color="tab:blue", alpha=0.8))
        ax.text(c + 0.5, r + 0.5, str(i), ha="center", va="center", color="white", fontsize=8)
    if title:
        ax.set_title(title)


def save_frame(env, path: str | Path, env_index: int = 0, title: str = "") -> Path:
    """Writes one picture of ``env`` (after ``reset()``) as a PNG, atomically."""
    fig, ax = new_figure(figsize=(0.45 * env.width + 1, 0.45 * env.height + 1))
    draw_frame(ax, env, env_index, title)
    return save_figure(fig, path)


__all__ = ["draw_frame", "save_frame"]
