"""The command line as a user meets it: bad input, SIGKILL + --resume, --list-envs (subprocesses)."""

import collections
import errno
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from robustgrad import _kernels
from robustgrad.ppo import checkpoints, cli, preset, rundir
from robustgrad.ppo.train import train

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


def test_the_cli_says_when_it_compiles_the_kernels_and_is_silent_when_they_load(monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMPILE_NOTICE_S", 0.05)
    monkeypatch.setattr(_kernels, "warm_up", lambda: time.sleep(0.5))  # a compilation: slow
    cli._warm_up_kernels()
    assert "compiling the geometric-median kernels" in capsys.readouterr().out
    monkeypatch.setattr(_kernels, "warm_up", lambda: None)  # loaded from the cache: at once
    cli._warm_up_kernels()
    time.sleep(0.1)
    assert capsys.readouterr().out == ""


def test_a_full_disk_gives_one_line_and_the_last_checkpoint_resumes(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    argv = [*TINY, "--total-steps", "384", "--run-dir", str(run_dir)]
    real_save, saves = torch.save, []

    def disk_fills_at_the_second_checkpoint(obj, file, *args, **kwargs):
        saves.append(1)
        if len(saves) == 2:
            file.write(b"half a checkpoint")
            raise OSError(errno.ENOSPC, "No space left on device", str(file.name))
        return real_save(obj, file, *args, **kwargs)

    monkeypatch.setattr(torch, "save", disk_fills_at_the_second_checkpoint)
    with pytest.raises(SystemExit) as stopped:
        cli.train_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stopped.value.code == 2 and len(err) == 1
    assert "No space left on device" in err[0] and "--resume" in err[0] and "Traceback" not in err[0]
    assert checkpoints.load_checkpoint(run_dir / rundir.CHECKPOINT)["iteration"] == 1  # the previous one, intact
    assert not list(run_dir.glob(".checkpoint.pt.*"))  # no temporary file left behind
    monkeypatch.setattr(torch, "save", real_save)
    cli.train_main([*argv, "--resume"])
    assert [r["iteration"] for r in rundir.read_jsonl(run_dir / rundir.METRICS)] == [1, 2, 3]


def test_an_unwritable_run_directory_gives_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    result = run("robustgrad-ppo", *TINY, "--total-steps", "128", "--run-dir", str(blocker / "run"), cwd=tmp_path)
    assert_one_line_error(result, "cannot write", str(blocker / "run"))


def test_resume_with_a_larger_total_continues_a_finished_run(tmp_path, saved_run, capsys):
    before = rundir.read_jsonl(saved_run / rundir.METRICS)
    cli.train_main(["--run-dir", str(saved_run), "--resume", "--total-steps", "512"])
    after = rundir.read_jsonl(saved_run / rundir.METRICS)
    assert [r["iteration"] for r in after] == [1, 2, 3, 4] and after[:2] == before
    assert rundir.read_config(saved_run)["total_steps"] == 512
    assert "[3/4]" in capsys.readouterr().out
    result = run("robustgrad-ppo", "--run-dir", str(saved_run), "--resume", "--total-steps", "256", cwd=tmp_path)
    assert_one_line_error(result, "already holds 512 steps", "--total-steps 256")


def test_the_progress_line_shows_elapsed_time_and_an_eta(monkeypatch, capsys):
    clock = iter([100.0, 160.0, 220.0])  # start, then one minute per iteration
    monkeypatch.setattr(time, "monotonic", lambda: next(clock))
    show = cli._print_progress(10)
    record = {"global_step": 0, "episodic_return": 1.0, "approx_kl": 0.01, "sps": 1000.0}
    show({**record, "iteration": 3})  # a resumed run: its first iteration here is the third
    show({**record, "iteration": 4})
    first, second = capsys.readouterr().out.splitlines()
    assert first.endswith("0:01:00 elapsed, ETA 0:07:00") and second.endswith("0:02:00 elapsed, ETA 0:06:00")


@pytest.mark.parametrize("where", ["missing", "empty"])
def test_resume_of_a_directory_without_a_run_says_so_and_starts_nothing(tmp_path, where):
    run_dir = tmp_path / "runs" / "hopp"  # a typo of runs/hopper
    if where == "empty":
        run_dir.mkdir(parents=True)
    result = run("robustgrad-ppo", "--run-dir", str(run_dir), "--resume", cwd=tmp_path)
    assert_one_line_error(result, f"--resume: {run_dir} {'does not exist' if where == 'missing' else 'holds no run'}",
                          "drop --resume to start a new one")
    assert result.returncode == 2
    assert not (run_dir / rundir.CONFIG).exists() and not (tmp_path / "runs" / "HalfCheetah-v5__ppo__1").exists()


def test_resume_of_a_finished_run_says_it_is_complete_and_exits_0(tmp_path, saved_run):
    before = rundir.read_jsonl(saved_run / rundir.METRICS)
    result = run("robustgrad-ppo", "--run-dir", str(saved_run), "--resume", cwd=tmp_path)
    assert result.returncode == 0 and result.stderr == ""
    assert "already complete (2 iterations)" in result.stdout and "[" not in result.stdout  # no iteration ran
    assert rundir.read_jsonl(saved_run / rundir.METRICS) == before


@pytest.mark.slow
def test_the_main_job_script_adds_its_defaults_only_where_none_is_given(tmp_path):
    script = Path(__file__).resolve().parents[1] / "scripts" / "run.sh"
    tiny = ["--total-steps", "256", "--steps-per-iteration", "128", "--num-minibatches", "4"]
    for extra, (env, algo) in (([], ("HalfCheetah-v5", "robust-ppo-noclip")),
                               (["--algo", "ppo", "--env", "InvertedPendulum-v5"], ("InvertedPendulum-v5", "ppo"))):
        run_dir = tmp_path / algo
        result = subprocess.run(["bash", str(script), *tiny, *extra, "--run-dir", str(run_dir)], env=ENV,
                                capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stderr[-2000:]
        config = rundir.read_config(run_dir)
        assert (config["env"], config["algo"], config["total_steps"]) == (env, algo, 256)


def test_plot_refuses_a_file_as_out_and_a_run_with_no_iteration(tmp_path, saved_run):
    target = tmp_path / "figure.png"
    target.write_bytes(b"not a directory")
    result = run("robustgrad-plot", str(saved_run), "--out", str(target), cwd=tmp_path)
    assert_one_line_error(result, f"--out {target} is a file: give a directory")
    (saved_run / rundir.METRICS).write_text("")  # a run killed before its first iteration ended
    result = run("robustgrad-plot", str(saved_run), "--out", str(tmp_path / "figs"), cwd=tmp_path)
    assert_one_line_error(result, "no finished iteration to plot in", str(saved_run))
    assert not (tmp_path / "figs").exists()


def test_the_help_texts_name_list_envs_and_show_no_restructuredtext(tmp_path):
    ppo = run("robustgrad-ppo", "--help", cwd=tmp_path)
    assert ppo.returncode == 0 and "robustgrad-ppo --list-envs" in " ".join(ppo.stdout.split())
    for tool, argv in (("robustgrad-eval", ["--help"]), ("robustgrad-plot", ["--help"]),
                       ("robustgrad-plot", ["paper", "--help"]), ("robustgrad-offpolicy", ["--help"])):
        result = run(tool, *argv, cwd=tmp_path)
        assert result.returncode == 0 and "``" not in result.stdout, (tool, argv)
    v2 = run("robustgrad-ppo", "--env", "HalfCheetah-v2", "--total-steps", "2048", "--run-dir", str(tmp_path / "r"),
             cwd=tmp_path)
    assert_one_line_error(v2, "use HalfCheetah-v5", "docs/guide/ppo.md")
