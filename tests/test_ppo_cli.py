"""The command line as a user meets it: bad input, SIGKILL + --resume, --list-envs (subprocesses)."""

import collections
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from robustgrad.ppo import preset, rundir, train

BIN = Path(sys.executable).parent
ENV = {**os.environ, "MUJOCO_GL": "disable"}
TINY = ["--env", "InvertedPendulum-v5", "--steps-per-iteration", "128", "--num-minibatches", "4"]


def run(tool, *argv, cwd):
    return subprocess.run([str(BIN / tool), *argv], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120)


def assert_one_line_error(result, *fragments):
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture
def saved_run(tmp_path):
    return train(preset("ppo", env="InvertedPendulum-v5", total_steps=256, steps_per_iteration=128,
                        num_minibatches=4, run_dir=str(tmp_path / "saved")))


def test_unknown_env_id(tmp_path):
    result = run("robustgrad-ppo", "--env", "Hopperr-v5", "--run-dir", str(tmp_path / "r"), cwd=tmp_path)
    assert_one_line_error(result, "unknown environment id", "Hopper-v5", "--list-envs")
    assert not (tmp_path / "r").exists()


def test_unknown_algo(tmp_path):
    assert_one_line_error(run("robustgrad-ppo", "--algo", "trpo", cwd=tmp_path), "unknown algo", "robust-ppo-noclip")


@pytest.mark.parametrize("steps", ["0", "-2048"])
def test_non_positive_steps(tmp_path, steps):
    assert_one_line_error(run("robustgrad-ppo", "--total-steps", steps, cwd=tmp_path), "--total-steps", "positive")


def test_run_dir_that_holds_another_run(tmp_path, saved_run):
    result = run("robustgrad-ppo", *TINY, "--total-steps", "256", "--run-dir", str(saved_run), cwd=tmp_path)
    assert_one_line_error(result, "already holds a run", "--resume")
    result = run("robustgrad-ppo", "--run-dir", str(saved_run), "--resume", "--seed", "7", cwd=tmp_path)
    assert_one_line_error(result, "holds a different run", "seed=1 (given 7)")


@pytest.mark.parametrize("damage", ["truncated", "garbage", "foreign"])
def test_corrupt_checkpoint(tmp_path, saved_run, damage):
    path = saved_run / rundir.CHECKPOINT
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:1000])
    elif damage == "garbage":
        path.write_bytes(b"\x80\x04not a checkpoint")
    else:  # a torch file that would run code when unpickled without weights_only
        torch.save({"evil": collections.OrderedDict}, path)
    assert_one_line_error(run("robustgrad-ppo", "--run-dir", str(saved_run), "--resume", cwd=tmp_path),
                          "checkpoint")
    assert_one_line_error(run("robustgrad-eval", str(saved_run), cwd=tmp_path), "checkpoint")


def test_eval_and_plot_of_a_directory_that_holds_no_run(tmp_path):
    assert_one_line_error(run("robustgrad-eval", str(tmp_path), cwd=tmp_path), "holds no run")
    assert_one_line_error(run("robustgrad-plot", str(tmp_path), "--out", str(tmp_path / "f"), cwd=tmp_path),
                          "holds no run")


def test_list_envs(tmp_path):
    result = run("robustgrad-ppo", "--list-envs", cwd=tmp_path)
    assert result.returncode == 0
    ids = result.stdout.split()
    assert "HalfCheetah-v5" in ids and "dm_control/cheetah-run-v0" in ids


def _wait_for(predicate, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_sigkill_then_resume_leaves_no_gap_and_no_duplicate(tmp_path):
    run_dir = tmp_path / "run"
    iterations = 24
    command = [str(BIN / "robustgrad-ppo"), *TINY, "--total-steps", str(128 * iterations), "--run-dir", str(run_dir)]
    metrics = run_dir / rundir.METRICS
    rng = random.Random(0)

    def lines():
        return metrics.read_text().count("\n") if metrics.exists() else 0

    # Kill 1: as soon as the run directory exists (before any checkpoint); kill 2 and 3: at random
    # moments after a few more iterations. Each restart is `--run-dir DIR --resume` alone.
    for kill, wait in enumerate([lambda: (run_dir / rundir.CONFIG).exists(),
                                 lambda: lines() >= 3, lambda: lines() >= 9]):
        argv = command if kill == 0 else [str(BIN / "robustgrad-ppo"), "--run-dir", str(run_dir), "--resume"]
        process = subprocess.Popen(argv, cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _wait_for(lambda: wait() or process.poll() is not None)
        time.sleep(rng.uniform(0.0, 0.3))
        process.send_signal(signal.SIGKILL)
        process.wait()
        # Whatever the moment, the logs never hold a gap or a duplicate.
        seen = [r["iteration"] for r in rundir.read_jsonl(metrics)]
        assert seen == sorted(set(seen)) and seen == list(range(1, len(seen) + 1))
    result = run("robustgrad-ppo", "--run-dir", str(run_dir), "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert [r["iteration"] for r in rundir.read_jsonl(metrics)] == list(range(1, iterations + 1))
    assert result.stdout.strip().splitlines()[-1] == f"run directory: {run_dir}"
