"""The experiments layer: what becomes of finished runs (Garg et al. 2021's figures and docs/RESULTS.md).

- :mod:`~robustgrad.experiments.records`: the run data model (:class:`~robustgrad.experiments.records.Run`), the
  results store's writer and reader, the loaders of run directories and records, a run's final return;
- :mod:`~robustgrad.experiments.stats`: statistics over runs (rliable's IQM, probability of improvement,
  stratified bootstraps), curves over runs, normalised scores;
- :mod:`~robustgrad.experiments.figures`: the paper's figures; :mod:`~robustgrad.experiments.plot`: quick figures
  of run directories;
- :mod:`~robustgrad.experiments.tables`: docs/RESULTS.md's tables, rebuilt from the store;
- :mod:`~robustgrad.experiments.sweep`: grids of reference-PPO runs (``robustgrad-sweep``);
- :mod:`~robustgrad.experiments.cli`: ``robustgrad-plot``.

Layers import downward only: the core (``robustgrad.*``) ← the reference PPO (``robustgrad.ppo``) ← experiments ←
their command lines. Reading records and building tables and figures imports no torch, gymnasium, tensorboard,
numba or mujoco (only the sweep, which trains, does).
"""
