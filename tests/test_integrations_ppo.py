"""The reference PPO on both families: 2-iteration smoke runs (CI), every preset and the probe on a dm-control
task through ``robustgrad-ppo``, evaluation with restored statistics, ``--list-envs``."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import integrations
from robustgrad.ppo import ALGOS, preset, rundir
from robustgrad.ppo.train import train
from robustgrad.ppo.evaluate import evaluate
from robustgrad.ppo.cli import train_main

DM_CONTROL = "dm_control/cheetah-run-v0"
SMOKE = ["--steps-per-iteration", "256", "--num-minibatches", "4", "--total-steps", "512"]


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", DM_CONTROL])
def test_two_iteration_smoke_run_and_evaluation(env_id, tmp_path):
    run_dir = train(preset("ppo", env=env_id, total_steps=512, steps_per_iteration=256, num_minibatches=4,
                           run_dir=str(tmp_path / "run")))
    records = rundir.read_jsonl(run_dir / rundir.METRICS)
    assert [r["global_step"] for r in records] == [256, 512]
    assert all(np.isfinite(r["losses/value_loss"]) and np.isfinite(r["approx_kl"]) for r in records)
    checkpoint = torch.load(run_dir / rundir.CHECKPOINT, weights_only=True)
    obs_rms = checkpoint["normalization"][0]["obs_rms"]
    assert obs_rms["count"] > 512 and obs_rms["mean"].shape == integrations.make_env(env_id).observation_space.shape

    result = evaluate(run_dir, episodes=1)  # 1000 steps: statistics restored from the checkpoint, frozen
    assert result["episodes"] == 1 and np.isfinite(result["mean_return"])


@pytest.mark.parametrize("algo", ALGOS)
def test_every_preset_and_the_probe_run_on_dm_control_through_the_cli(algo, tmp_path, capsys):
    run_dir = tmp_path / algo
    extra = ["--probe-offpolicy-at", "2"] if algo == "ppo-noclip" else []
    train_main(["--env", DM_CONTROL, "--algo", algo, *SMOKE, "--probe", *extra, "--run-dir", str(run_dir)])
    out = [line for line in capsys.readouterr().out.strip().splitlines() if not line.startswith("compiling")]
    assert out[0].startswith("[1/2] step       256") and out[-1] == f"run directory: {run_dir}"
    assert [r["iteration"] for r in rundir.read_jsonl(run_dir / rundir.METRICS)] == [1, 2]
    tails = rundir.read_jsonl(run_dir / rundir.TAILS)
    on_policy = [(r["iteration"], r["network"]) for r in tails if r["phase"] == "on-policy"]
    assert on_policy == [(1, "actor"), (1, "critic")]
    assert all(np.isfinite(r["kurtosis"]) for r in tails if "kurtosis" in r)
    if extra:  # 40 critic and 40 actor steps, each with the progressive heuristics (Sec. 4.3)
        off_policy = [r for r in tails if r["phase"] == "off-policy"]
        assert {r["variant"] for r in off_policy} == {"update", "ratio-clip", "ratio-clip+grad-clip",
                                                      "value-clip", "value-clip+grad-clip"}
        assert len({(r["network"], r["step"]) for r in off_policy}) == 80


def test_console_script_trains_on_dm_control(tmp_path):
    command = [str(Path(sys.executable).parent / "robustgrad-ppo"), "--env", DM_CONTROL, *SMOKE,
               "--run-dir", str(tmp_path / "run")]
    result = subprocess.run(command, cwd=tmp_path, env={**os.environ, "MUJOCO_GL": "disable"},
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == f"run directory: {tmp_path / 'run'}"


def test_cli_refuses_a_misspelt_dm_control_task_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train_main(["--env", "dm_control/cheetah-runn-v0", "--run-dir", str(tmp_path / "r")])
    assert exit_info.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("robustgrad-ppo: error: unknown environment id 'dm_control/cheetah-runn-v0'")
    assert "close matches: dm_control/cheetah-run-v0" in line and "--list-envs" in line
    assert not (tmp_path / "r").exists()


def test_list_envs_prints_both_families(capsys):
    train_main(["--list-envs"])
    ids = capsys.readouterr().out.split()
    assert ids == integrations.list_envs()
    assert {"Humanoid-v5", "dm_control/cheetah-run-v0", "dm_control/hopper-hop-v0"} <= set(ids)


def test_dm_control_probe_example_trains_and_probes(tmp_path, capsys):
    path = Path(__file__).resolve().parents[1] / "examples" / "dm_control_probe.py"
    spec = importlib.util.spec_from_file_location("dm_control_probe", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    reports = example.main(["--iterations", "1", "--minibatches", "2", "--run-dir", str(tmp_path / "run")])
    assert [len(reports["actor"]), len(reports["critic"])] == [2, 2]
    assert all(r["n"] == 64 and np.isfinite(r["kurtosis"]) for rows in reports.values() for r in rows)
    assert "tails.jsonl iteration 1 actor" in capsys.readouterr().out
