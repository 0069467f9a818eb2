"""Draw an environment's start layout as a PNG (used for the pictures in docs/environments.md).

    python scripts/draw_map.py env=box_pushing robots=2 out=docs/figures/box_pushing_default.png

Any override of ``python train.py`` works (``env=box_pushing_rooms``, ``env.layout=...``, ``seed=``).
"""

from __future__ import annotations

import sys

from dcm_torchrl.compose import compose_config
from dcm_torchrl.envs import make_env
from dcm_torchrl.render import save_frame


def main(argv: list[str]) -> int:
    out = "map.png"
    overrides = []
    for arg in argv:
        if arg.startswith("out="):
            out = arg.split("=", 1)[1]
        else:
            overrides.append(arg)
    cfg = compose_config(overrides).config
    env = make_env(cfg.env, n_robots=cfg.robots, num_envs=1, seed=cfg.seed)
    env.reset()
    title = f"{cfg.env.name}, seed {cfg.seed}"
    if hasattr(env, "shortest_steps"):
        title += f" (BFS optimum: {env.shortest_steps()} steps)"
    print(save_frame(env, out, title=title))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
