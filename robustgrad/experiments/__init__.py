"""The experiments layer: what becomes of finished runs (Garg et al. 2021's figures and docs/RESULTS.md).

- `records`: the run data model (`Run`), the
  results store's writer and reader, the loaders of run directories and records, a run's final return;
- `stats`: statistics over runs (rliable's IQM, probability of improvement,
  stratified bootstraps), curves over runs, normalised scores;
- `figures`: the paper's figures; `plot`: quick figures
  of run directories;
- `tables`: docs/RESULTS.md's tables, rebuilt from the store;
- `sweep`: grids of reference-PPO runs (`robustgrad-sweep`);
- `cli`: `robustgrad-plot`.

Layers import downward only: the core (`robustgrad.*`) ← the reference PPO (`robustgrad.ppo`) ← experiments ←
their command lines. Reading records and building tables and figures imports no torch, gymnasium, tensorboard,
numba or mujoco (only the sweep, which trains, does).
"""
