"""The env factory on both families: wrapper stack, Gymnasium's checker, seeding, time limits, unknown ids,
normalisation statistics (save, checkpoint, restore, freeze)."""

import doctest
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.error import InvalidBound
from gymnasium.utils.env_checker import check_env

import integrations
import integrations.factory
import integrations.registry
import integrations.wrappers
from robustgrad.ppo import checkpoints

DM_CONTROL_TASKS = [f"dm_control/{task}-v0" for task in
                    ("cartpole-swingup", "cheetah-run", "walker-walk", "hopper-hop", "finger-spin", "reacher-easy")]
ALL_TASKS = [*integrations.MUJOCO_TASKS, *DM_CONTROL_TASKS]
RAW = dict(normalize_obs=False, normalize_reward=False)


def _random_steps(env, steps):
    """Step ``env`` with its own (seeded) action space; yield each observation and reward."""
    obs, _ = env.reset()
    yield obs, 0.0
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        yield obs, reward
        if terminated or truncated:
            obs, _ = env.reset()
            yield obs, 0.0


@pytest.mark.parametrize("env_id", ALL_TASKS)
def test_every_task_gives_finite_flat_float32_observations(env_id):
    env = integrations.make_env(env_id, seed=0)
    bare = gym.make(env_id)
    assert env.observation_space.shape == (gym.spaces.flatdim(bare.observation_space),)
    assert env.observation_space.dtype == np.float32
    for obs, reward in _random_steps(env, 300):
        assert obs.dtype == np.float32 and obs.ndim == 1 and obs.shape == env.observation_space.shape
        assert np.isfinite(obs).all() and np.abs(obs).max() <= 10.0 and np.isfinite(reward)
    env.close()
    bare.close()


@pytest.mark.filterwarnings("ignore::UserWarning")  # the checker's advice on unbounded spaces (ClipAction's)
@pytest.mark.parametrize("env_id", ALL_TASKS)
def test_wrapped_env_passes_gymnasiums_checker(env_id):
    # The running statistics change between two resets by design, which the checker's reset-determinism
    # test flags: check the stack without them, and the full stack with them frozen.
    check_env(integrations.make_env(env_id, seed=0, **RAW), skip_render_check=True)
    full = integrations.make_env(env_id, seed=0)
    integrations.freeze_normalization(full)
    check_env(full, skip_render_check=True)


def test_dm_control_observations_are_the_flattened_float64_dict_cast_to_float32():
    env = integrations.make_env("dm_control/walker-walk-v0", seed=0, **RAW)
    bare = gym.make("dm_control/walker-walk-v0")
    assert isinstance(bare.observation_space, gym.spaces.Dict)  # height (a scalar), orientations, velocity
    obs, _ = env.reset(seed=5)
    dict_obs, _ = bare.reset(seed=5)
    expected = gym.spaces.flatten(bare.observation_space, dict_obs)
    assert expected.dtype == np.float64 and obs.dtype == np.float32
    np.testing.assert_array_equal(obs, expected.astype(np.float32))


def test_dm_control_time_limit_arrives_as_truncation():
    env = integrations.make_env("dm_control/cartpole-swingup-v0", seed=0, **RAW)
    env.reset()
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    for step in range(1, 1001):
        _, _, terminated, truncated, info = env.step(zero)
        assert not terminated
        if truncated:
            break
    assert step == 1000 and info["episode"]["l"] == 1000


def test_registered_ids_pass_straight_through():
    env = integrations.make_env("Pendulum-v1", seed=0, **RAW)
    obs, _ = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (3,)
    discrete = integrations.make_env("CartPole-v1", seed=0)  # a Discrete action space is left as it is
    assert isinstance(discrete.action_space, gym.spaces.Discrete)
    discrete.step(discrete.action_space.sample())


# ------------------------------------------------------------------------------------------------
# Seeding
# ------------------------------------------------------------------------------------------------


def _trajectory(env_id, seed, steps=40):
    env = integrations.make_env(env_id, seed=seed)
    act_dim = env.action_space.shape[0]
    observations, rewards = [env.reset()[0]], []
    for action in np.linspace(-1, 1, steps * act_dim, dtype=np.float32).reshape(steps, act_dim):
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    return np.stack(observations), np.array(rewards)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5", "dm_control/cheetah-run-v0",
                                    "dm_control/walker-walk-v0"])
def test_same_seed_same_first_observation_and_trajectory(env_id):
    obs, rewards = _trajectory(env_id, 3)
    obs_again, rewards_again = _trajectory(env_id, 3)
    np.testing.assert_array_equal(obs, obs_again)
    np.testing.assert_array_equal(rewards, rewards_again)
    assert not np.array_equal(obs[0], _trajectory(env_id, 4, steps=0)[0][0])


@pytest.mark.parametrize("env_id", ["Hopper-v5", "dm_control/finger-spin-v0"])
def test_seeded_reset_and_action_sampling_are_reproducible(env_id):
    first, second = integrations.make_env(env_id, seed=7, **RAW), integrations.make_env(env_id, seed=7, **RAW)
    np.testing.assert_array_equal([first.action_space.sample() for _ in range(5)],
                                  [second.action_space.sample() for _ in range(5)])
    for env in (first, second):  # an explicit seed restarts the task's generator
        env.reset()
    np.testing.assert_array_equal(first.reset(seed=11)[0], second.reset(seed=11)[0])


def test_vector_env_copies_are_seeded_apart_and_reproducibly():
    def first_obs(seed):
        return integrations.make_vector_env("dm_control/cheetah-run-v0", 2, seed=seed, **RAW).reset()[0]

    obs = first_obs(0)
    np.testing.assert_array_equal(obs, first_obs(0))
    assert not np.array_equal(obs[0], obs[1])
    np.testing.assert_array_equal(obs[1], first_obs(1)[0])  # copy i is seeded seed + i


# ------------------------------------------------------------------------------------------------
# Actions and options
# ------------------------------------------------------------------------------------------------


def test_rescaled_actions_span_the_tasks_bounds():
    rescaled = integrations.make_env("InvertedPendulum-v5", seed=0, rescale_actions=True, **RAW)
    native = integrations.make_env("InvertedPendulum-v5", seed=0, **RAW)  # bounds ±3
    rescaled.reset(), native.reset()
    for action in (0.5, 1.0, 4.0):  # 4.0 is clipped to 1.0 (±3 natively)
        obs, *_ = rescaled.step(np.array([action], dtype=np.float32))
        expected, *_ = native.step(np.array([3.0 * min(action, 1.0)], dtype=np.float32))
        np.testing.assert_allclose(obs, expected, rtol=1e-6)


def test_unclipped_actions_reach_the_task():
    env = integrations.make_env("InvertedPendulum-v5", seed=0, clip_actions=False, **RAW)
    assert env.action_space == gym.make("InvertedPendulum-v5").action_space
    assert not any(isinstance(w, gym.wrappers.ClipAction) for w in _wrappers(env))


def _wrappers(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


@pytest.mark.parametrize("options, message", [
    (dict(obs_clip=0.0), "obs_clip must be positive or None, got 0.0"),
    (dict(reward_clip=-1.0), "reward_clip must be positive or None, got -1.0"),
    (dict(gamma=1.5), r"gamma must lie in \[0, 1\], got 1.5"),
])
def test_options_out_of_range_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        integrations.make_env("Hopper-v5", **options)


def test_rescaling_needs_a_bounded_box():
    with pytest.raises(ValueError, match="rescale_actions needs a Box action space; CartPole-v1 has Discrete"):
        integrations.make_env("CartPole-v1", rescale_actions=True)
    with pytest.raises(ValueError, match="num_envs must be at least 1, got 0"):
        integrations.make_vector_env("Hopper-v5", 0)


def test_clip_observation_clips_and_bounds_its_space():
    env = integrations.ClipObservation(gym.make("Hopper-v5"), bound=0.05)
    assert env.observation_space.high.max() == 0.05 and env.observation_space.dtype == np.float64
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(env.action_space.sample())
    with pytest.raises(InvalidBound, match="bound must be positive, got -1"):
        integrations.ClipObservation(gym.make("Hopper-v5"), bound=-1)
    with pytest.raises(TypeError, match="needs a Box observation space"):
        integrations.ClipObservation(gym.make("dm_control/cheetah-run-v0"), bound=1.0)


# ------------------------------------------------------------------------------------------------
# Ids
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id, expected", [
    ("HalfCheeta-v5", "close matches: HalfCheetah-v5"),
    ("halfcheetah", "close matches: HalfCheetah-v5"),
    ("cheetah-run-v0", "close matches: dm_control/cheetah-run-v0"),
    ("dm_control/cheetah_run-v0", "close matches: dm_control/cheetah-run-v0"),
])
def test_unknown_id_lists_close_matches_and_how_to_list_tasks(env_id, expected):
    with pytest.raises(integrations.UnknownEnvError, match=f"unknown environment id '{env_id}'; {expected}") as info:
        integrations.make_env(env_id)
    assert "`robustgrad-ppo --list-envs`" in str(info.value)
    with pytest.raises(integrations.UnknownEnvError, match="unknown environment id"):
        integrations.make_vector_env(env_id, 1, 0)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v2", "Humanoid-v3", "Reacher-v2"])
def test_the_papers_mujoco_py_versions_point_to_v5(env_id):
    name = env_id.split("-")[0]
    with pytest.raises(integrations.UnknownEnvError, match=f"mujoco-py version .* use {name}-v5"):
        integrations.make_env(env_id)


def test_dm_control_without_shimmy_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "shimmy", None)  # what an environment without the package raises
    with pytest.raises(integrations.UnknownEnvError, match="pip install 'dm-control==1.0.52' 'shimmy"):
        integrations.resolve_env_id("dm_control/not-registered-v0")
    assert integrations.resolve_env_id("Hopper-v5") == "Hopper-v5"  # MuJoCo never needs it


def test_list_envs_holds_both_families():
    mujoco, dm_control = integrations.list_envs("mujoco"), integrations.list_envs("dm_control")
    assert mujoco == list(integrations.MUJOCO_TASKS)
    assert set(DM_CONTROL_TASKS) <= set(dm_control) and len(dm_control) >= 50
    assert all(env_id in gym.registry and env_id.startswith(integrations.DM_CONTROL_PREFIX) for env_id in dm_control)
    assert integrations.list_envs() == mujoco + dm_control
    with pytest.raises(ValueError, match="family must be one of mujoco, dm_control or None, got 'atari'"):
        integrations.list_envs("atari")


# ------------------------------------------------------------------------------------------------
# Normalisation statistics
# ------------------------------------------------------------------------------------------------


def _run(env, steps=50):
    for _ in _random_steps(env, steps):
        pass


def test_normalisation_statistics_save_restore_and_freeze():
    trained = integrations.make_env("Hopper-v5", seed=0)
    _run(trained)
    state = integrations.get_normalization(trained)
    assert set(state) == {"obs_rms", "return_rms", "discounted_reward"}
    assert state["obs_rms"]["count"] > 50

    fresh = integrations.make_env("Hopper-v5", seed=1)
    integrations.set_normalization(fresh, state)
    restored = integrations.get_normalization(fresh)
    np.testing.assert_array_equal(restored["obs_rms"]["mean"], state["obs_rms"]["mean"])
    np.testing.assert_array_equal(restored["return_rms"]["var"], state["return_rms"]["var"])
    assert restored["discounted_reward"] == state["discounted_reward"]

    integrations.freeze_normalization(fresh)
    _run(fresh)
    frozen = integrations.get_normalization(fresh)
    np.testing.assert_array_equal(frozen["obs_rms"]["mean"], state["obs_rms"]["mean"])
    assert frozen["obs_rms"]["count"] == state["obs_rms"]["count"]

    integrations.freeze_normalization(fresh, frozen=False)
    _run(fresh)
    assert integrations.get_normalization(fresh)["obs_rms"]["count"] > state["obs_rms"]["count"]


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "dm_control/cheetah-run-v0"])
def test_statistics_restored_from_a_checkpoint_normalise_identically(env_id, tmp_path):
    trained = integrations.make_env(env_id, seed=0)
    _run(trained, steps=200)
    # The PPO's checkpoint path: arrays -> tensors -> torch.save, torch.load(weights_only=True) -> arrays.
    torch.save({"normalization": checkpoints.to_tensors(integrations.get_normalization(trained))}, tmp_path / "ckpt.pt")
    saved = checkpoints.to_arrays(torch.load(tmp_path / "ckpt.pt", weights_only=True)["normalization"])

    restored = integrations.make_env(env_id, seed=1)
    integrations.set_normalization(restored, saved)
    for env in (trained, restored):
        integrations.freeze_normalization(env)
    for env in (trained, restored):
        env.reset(seed=2)
    for _ in range(30):
        action = trained.action_space.sample()
        obs_a, reward_a, *_ = trained.step(action)
        obs_b, reward_b, *_ = restored.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert reward_a == reward_b
    assert integrations.get_normalization(restored)["obs_rms"]["count"] == saved["obs_rms"]["count"]


def _stock_stack(env_id, gamma=0.99, bound=10.0):
    """The default stack from Gymnasium's wrappers alone (stock running statistics)."""
    env = gym.make(env_id)
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    env = gym.wrappers.ClipAction(gym.wrappers.RecordEpisodeStatistics(env))
    env = gym.wrappers.NormalizeObservation(env)
    env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -bound, bound), env.observation_space)
    env = gym.wrappers.NormalizeReward(env, gamma=gamma)
    return gym.wrappers.ClipReward(env, -bound, bound)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "dm_control/cheetah-run-v0"])
def test_the_stack_normalises_bit_for_bit_like_stock_gymnasium(env_id):
    ours, stock = integrations.make_env(env_id), _stock_stack(env_id)
    assert isinstance(ours.get_wrapper_attr("obs_rms"), integrations.IncrementalRunningMeanStd)
    for env in (ours, stock):
        env.reset(seed=0)
    for action in np.random.default_rng(0).uniform(-2, 2, size=(300, ours.action_space.shape[0])):
        obs, reward, terminated, truncated, _ = ours.step(action)
        stock_obs, stock_reward, *_ = stock.step(action)
        np.testing.assert_array_equal(obs, stock_obs)
        assert reward == stock_reward and obs.dtype == stock_obs.dtype
        if terminated or truncated:
            ours.reset(), stock.reset()
    state, stock_rms = integrations.get_normalization(ours), stock.get_wrapper_attr("obs_rms")
    np.testing.assert_array_equal(state["obs_rms"]["var"], stock_rms.var)
    assert state["obs_rms"]["var"].dtype == stock_rms.var.dtype and state["obs_rms"]["count"] == stock_rms.count


def test_restoring_statistics_into_another_stack_or_task_is_refused():
    state = integrations.get_normalization(integrations.make_env("Hopper-v5", seed=0))
    with pytest.raises(ValueError, match="hold obs_rms, the environment was made without normalize_obs"):
        integrations.set_normalization(integrations.make_env("Hopper-v5", **RAW), state)
    with pytest.raises(ValueError, match=r"obs_rms has shape \(11,\), the environment's \(17,\)"):
        integrations.set_normalization(integrations.make_env("HalfCheetah-v5"), state)
    envs = integrations.make_vector_env("Hopper-v5", 1)
    with pytest.raises(TypeError, match="call it on each of envs.envs"):
        integrations.get_normalization(envs)


def test_vector_env_autoresets_on_the_same_step_with_normalised_final_obs():
    envs = integrations.make_vector_env("InvertedPendulum-v5", 2, seed=0)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    envs.reset(seed=0)
    for _ in range(100):
        obs, _, terminated, truncated, infos = envs.step(np.full((2, 1), 3.0, dtype=np.float32))
        if (terminated | truncated).any():
            break
    assert "final_obs" in infos and "episode" in infos["final_info"]
    final = infos["final_obs"][np.flatnonzero(infos["_final_obs"])[0]]
    assert final.dtype == np.float32 and np.abs(final).max() <= 10.0  # normalised and clipped


@pytest.mark.parametrize("module", [integrations, integrations.registry, integrations.factory,
                                    integrations.wrappers])
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_making_the_cheetahs_prints_no_mujoco_deprecation_and_other_warnings_still_reach_python(tmp_path):
    import os
    import subprocess
    import sys
    import warnings

    from integrations.factory import MUJOCO_DEPRECATION, mujoco_warning

    code = ("from integrations import make_env\n"
            "for env_id in ('HalfCheetah-v5', 'dm_control/cheetah-run-v0'):\n"
            "    make_env(env_id, seed=0).reset()\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "disable"})
    assert result.returncode == 0, result.stderr
    assert "settotalmass" not in result.stdout + result.stderr  # Gymnasium's (stdout) and dm-control's (absl log)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mujoco_warning(f"{MUJOCO_DEPRECATION} and will be removed")
        mujoco_warning("Nan, Inf or huge value in QACC at DOF 0. The simulation is unstable.")
    assert [str(w.message) for w in caught] == ["MuJoCo: Nan, Inf or huge value in QACC at DOF 0. The simulation is "
                                                "unstable."]
    assert caught[0].category is RuntimeWarning
