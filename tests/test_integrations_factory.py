"""The env factory: wrapper stack, seeding, unknown ids, normalisation statistics save/restore/freeze."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import integrations


@pytest.mark.parametrize("env_id", integrations.MUJOCO_TASKS)
def test_every_mujoco_task_gives_finite_flat_float32_observations(env_id):
    env = integrations.make_env(env_id, seed=0)
    obs, _ = env.reset()
    assert obs.dtype == np.float32 and obs.ndim == 1
    for _ in range(200):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and np.isfinite(obs).all() and np.isfinite(reward)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "Hopper-v5"])
def test_wrapped_env_passes_gymnasiums_checker(env_id):
    # Without the running statistics: they change between two resets by design, which the
    # checker's reset-determinism test would flag.
    env = integrations.make_env(env_id, seed=0, normalize_obs=False, normalize_reward=False)
    check_env(env, skip_render_check=True)


def test_registered_ids_pass_straight_through():
    env = integrations.make_env("Pendulum-v1", seed=0, normalize_obs=False, normalize_reward=False)
    obs, _ = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (3,)


def test_same_seed_same_first_observation_and_trajectory():
    def trajectory(seed):
        env = integrations.make_env("Hopper-v5", seed=seed)
        observations = [env.reset()[0]]
        for action in np.linspace(-1, 1, 30 * 3).reshape(30, 3):
            observations.append(env.step(action.astype(np.float32))[0])
        return np.stack(observations)

    np.testing.assert_array_equal(trajectory(3), trajectory(3))
    assert not np.array_equal(trajectory(3)[0], trajectory(4)[0])


def test_unknown_id_lists_close_matches():
    with pytest.raises(integrations.UnknownEnvError, match="close matches: HalfCheetah-v5.*--list-envs"):
        integrations.make_env("HalfCheeta-v5")
    with pytest.raises(integrations.UnknownEnvError, match="unknown environment id"):
        integrations.make_vector_env("NoSuchThing-v0", 1, 0)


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


def _run(env, steps=50):
    env.reset()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()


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


def test_restoring_statistics_into_another_stack_is_refused():
    state = integrations.get_normalization(integrations.make_env("Hopper-v5", seed=0))
    bare = integrations.make_env("Hopper-v5", seed=0, normalize_obs=False, normalize_reward=False)
    with pytest.raises(ValueError, match="obs_rms"):
        integrations.set_normalization(bare, state)


def test_list_envs_holds_the_mujoco_tasks():
    ids = integrations.list_envs()
    assert set(integrations.MUJOCO_TASKS) <= set(ids)
