"""The benchmark at the paper's example settings (its Figure 1): a PNG grid of rendered frames.

    python experiments/figures.py [--out docs/envs.png] [--seed 0]

Top row: CarRacing at psi = (0.31, 0.05) (the default: easy) and (0.71, 0.13) (the hardest in the curriculum
range), each after 90 steps of gentle throttle, with the 96 x 96 observation the agent sees inset. Bottom row:
the walker at (2.5, 0, 0) and (3.0, 0.2, 0.01) at the start of the course (the first view spans 20 m).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402, F401  (registers the environments)

SETTINGS = {
    "carracing": [(0.31, 0.05), (0.71, 0.13)],
    "walker": [(2.5, 0.0, 0.0), (3.0, 0.2, 0.01)],
}


def carracing_frames(psi, seed: int, steps: int = 90):
    """The rgb_array frame and the 96 x 96 observation after `steps` steps of light throttle, straight ahead."""
    env = gym.make("CarRacingObstacles-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=seed, options={"params": psi})
    for _ in range(steps):
        obs, *_ = env.step(np.array([0.0, 0.1, 0.0], dtype=np.float32))
    frame = env.render()
    n_obstacles = len(env.unwrapped.obstacles)
    env.close()
    return frame, obs["image"], n_obstacles


def walker_frame(psi, seed: int):
    env = gym.make("BipedalWalkerTerrain-v0", render_mode="rgb_array")
    _, info = env.reset(seed=seed, options={"params": psi})
    frame = env.render()
    env.close()
    return frame, info["pits"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "envs.png"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 9), layout="constrained")
    for ax, psi in zip(axes[0], SETTINGS["carracing"], strict=True):
        frame, image, n_obstacles = carracing_frames(psi, args.seed)
        ax.imshow(frame)
        inset = ax.inset_axes([0.02, 0.02, 0.3, 0.45])
        inset.imshow(image)
        inset.set_xticks([])
        inset.set_yticks([])
        inset.set_title("observation (96 x 96)", fontsize=8)
        ax.set_title(f"CarRacing, kappa = {psi[0]}, p = {psi[1]} ({n_obstacles} obstacles)")
    for ax, psi in zip(axes[1], SETTINGS["walker"], strict=True):
        frame, n_pits = walker_frame(psi, args.seed)
        ax.imshow(frame)
        ax.set_title(f"Walker, f = {psi[0]}, rho = {psi[1]}, s = {psi[2]} ({n_pits} pits on the course)")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"The benchmark at the paper's example settings (seed {args.seed})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
