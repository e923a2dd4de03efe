"""The reference PPO of Garg et al. (ICML 2021): PPO, PPO-NoClip, Robust-PPO-NoClip, A2C and PPO-AdvClip.

Read in this order: `config` (the one `Args` dataclass and its presets),
`agent` (actor, critic, Gaussian formulas), `losses`
(Eq. 1–4 and A2C, per sample), `train` (the loop),
`analysis` (the App. E probe protocol), `rundir` (the run
directory) and `checkpoints`, `evaluate` and `cli`.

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
