"""The reference PPO of Garg et al. (ICML 2021): PPO, PPO-NoClip, Robust-PPO-NoClip, A2C and PPO-AdvClip.

Read in this order: :mod:`~robustgrad.ppo.config` (the one ``Args`` dataclass and its presets),
:mod:`~robustgrad.ppo.agent` (actor, critic, Gaussian formulas), :mod:`~robustgrad.ppo.losses`
(Eq. 1–4 and A2C, per sample), :mod:`~robustgrad.ppo.train` (the loop),
:mod:`~robustgrad.ppo.analysis` (the App. E probe protocol), :mod:`~robustgrad.ppo.rundir` (the run
directory) and :mod:`~robustgrad.ppo.checkpoints`, :mod:`~robustgrad.ppo.evaluate` and :mod:`~robustgrad.ppo.cli`.

The package itself holds only the configuration (no torch is imported with it); the loop and the evaluation are
their modules' functions, so that no submodule is shadowed by a function of its name.

Examples:
    >>> from robustgrad.ppo import preset
    >>> from robustgrad.ppo.train import train
    >>> args = preset("ppo", env="InvertedPendulum-v5", total_steps=40_960, run_dir="runs/ip")
    >>> run_dir = train(args)  # doctest: +SKIP
"""

from robustgrad.ppo.config import ALGOS, PRESETS, Args, ConfigError, preset, validate

__all__ = ["ALGOS", "PRESETS", "Args", "ConfigError", "preset", "validate"]
