"""Train the reference PPO from Python, evaluate it, and plot it: the library calls behind ``robustgrad-ppo``.

Each algorithm of the paper is a preset of one config dataclass; any field can be overridden.

    MUJOCO_GL=disable python examples/train_ppo.py --algo robust-ppo-noclip --total-steps 40960
"""

from __future__ import annotations

import argparse

from robustgrad.ppo import ALGOS, preset
from robustgrad.ppo.train import train
from robustgrad.ppo.evaluate import evaluate
from robustgrad.experiments.plot import plot_runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGOS, default="ppo")
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--total-steps", type=int, default=40_960)
    parser.add_argument("--run-dir", default="runs/example")
    options = parser.parse_args()

    args = preset(options.algo, env=options.env, total_steps=options.total_steps, run_dir=options.run_dir,
                  resume=True)  # re-running the script continues (or skips) the run instead of refusing
    run_dir = train(args, progress=lambda r: print(f"iteration {r['iteration']}: return {r['episodic_return']}"))
    print(evaluate(run_dir, episodes=5))
    print(plot_runs([run_dir], f"{run_dir}/figures"))


if __name__ == "__main__":
    main()
