"""GAE and bootstrapping through the PPO's own rollout code, on a scripted env with known rewards,
terminations and truncations."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import integrations
from robustgrad import gae
from robustgrad.ppo.agent import Actor, numpy_mean
from robustgrad.ppo import preset
from robustgrad.ppo.train import Rollout, bootstrap_values, collect_rollout, env_options, episode_statistics

SCRIPTED_ID = "RobustgradTest/Scripted-v0"
# (length, how it ends) of consecutive episodes; the last one is still running when the rollout stops.
EPISODES = [(3, "terminated"), (2, "truncated"), (10, "running")]


class ScriptedEnv(gym.Env):
    """Observation [step in episode, episode index]; reward 1 + step + 10·episode; scripted endings."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode = 0 if seed is not None else self.episode + 1  # a seeded reset restarts the script
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        return np.array([self.t, self.episode], dtype=np.float32)

    def step(self, action):
        reward = 1.0 + self.t + 10.0 * self.episode
        self.t += 1
        length, ending = EPISODES[self.episode]
        done = self.t == length
        return self._obs(), reward, done and ending == "terminated", done and ending == "truncated", {}


gym.register(SCRIPTED_ID, entry_point=ScriptedEnv)


def critic(obs: torch.Tensor) -> torch.Tensor:
    """A known value function: V([t, e]) = t + 100·e."""
    return obs[:, 0] + 100.0 * obs[:, 1]


def _rollout(num_steps: int):
    envs = integrations.make_vector_env(SCRIPTED_ID, 1, seed=0, normalize_obs=False, normalize_reward=False)
    obs, _ = envs.reset(seed=0)
    buf = Rollout(num_steps, 1, obs_dim=2, act_dim=1)
    next_obs = collect_rollout(envs, Actor(2, 1), obs, buf)
    return buf, next_obs


def test_rollout_stores_real_transitions_and_episode_statistics():
    buf, next_obs = _rollout(7)
    # SAME_STEP autoreset: step 3 starts episode 1 straight away (no dummy step with reward 0).
    np.testing.assert_array_equal(buf.obs[:, 0].numpy(), [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [0, 2], [1, 2]])
    np.testing.assert_array_equal(buf.rewards[:, 0], [1, 2, 3, 11, 12, 21, 22])
    np.testing.assert_array_equal(buf.terminated[:, 0], [0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(buf.truncated[:, 0], [0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(next_obs, [[2, 2]])
    assert buf.episode_returns == [6.0, 23.0] and buf.episode_lengths == [3, 2]
    assert episode_statistics(buf) == {"episodic_return": 14.5, "episodic_length": 2.5, "episodes": 2}
    early, _ = _rollout(2)  # no episode ended yet
    assert episode_statistics(early) == {"episodic_return": None, "episodic_length": None, "episodes": 0}
    # Only the truncated episode keeps its final observation: it is bootstrapped.
    assert [(t, i) for t, i, _ in buf.final_obs] == [(4, 0)]
    np.testing.assert_array_equal(buf.final_obs[0][2], [2, 1])


def test_truncation_bootstraps_from_final_obs_and_termination_does_not():
    buf, next_obs = _rollout(7)
    values, next_values = bootstrap_values(critic, buf, next_obs)
    np.testing.assert_array_equal(values[:, 0].numpy(), [0, 1, 2, 100, 101, 200, 201])
    # t=2 terminated (its next value is the reset obs, never read); t=4 truncated → V(final obs [2, 1]) = 102;
    # t=6 is the end of the rollout → V(next_obs [2, 2]) = 202.
    expected_next = [1, 2, 100, 101, 102, 201, 202]
    np.testing.assert_array_equal(next_values[:, 0].numpy(), expected_next)

    gamma, lam = 0.9, 0.8
    rewards = torch.from_numpy(buf.rewards)
    advantages = gae(rewards, values, next_values, torch.from_numpy(buf.terminated),
                     torch.from_numpy(buf.truncated), gamma=gamma, lam=lam)

    # Hand computation: δ_t = r_t + γ·V_next·(1 − term) − V_t, Â_t = δ_t + γλ·Â_{t+1} within an episode.
    r = [1, 2, 3, 11, 12, 21, 22]
    v = [0, 1, 2, 100, 101, 200, 201]
    delta = [r[t] + gamma * expected_next[t] * (t != 2) - v[t] for t in range(7)]
    episode_end = {2, 4}
    expected, running = [0.0] * 7, 0.0
    for t in reversed(range(7)):
        running = delta[t] + (0.0 if t in episode_end else gamma * lam * running)
        expected[t] = running
    np.testing.assert_allclose(advantages[:, 0].numpy(), expected, rtol=1e-5)
    # The terminated step's advantage is its reward minus its value, nothing from the next episode.
    assert advantages[2, 0].item() == 3 - 2
    # The truncated step bootstraps V(final obs) = 102, not V(reset obs) = 200.
    np.testing.assert_allclose(advantages[4, 0].item(), 12 + gamma * 102 - 101, rtol=1e-5)


def test_vector_rollout_keeps_envs_apart():
    envs = integrations.make_vector_env(SCRIPTED_ID, 2, seed=0, normalize_obs=False, normalize_reward=False)
    obs, _ = envs.reset(seed=0)
    buf = Rollout(5, 2, obs_dim=2, act_dim=1)
    next_obs = collect_rollout(envs, Actor(2, 1), obs, buf)
    assert [(t, i) for t, i, _ in buf.final_obs] == [(4, 0), (4, 1)]
    values, next_values = bootstrap_values(critic, buf, next_obs)
    np.testing.assert_array_equal(next_values[4].numpy(), [102, 102])
    assert buf.episode_lengths == [3, 3, 2, 2]


def test_numpy_mean_equals_the_torch_actor_and_ignores_later_updates():
    torch.manual_seed(0)
    actor = Actor(17, 6)
    for layer in actor.mean[::2]:  # away from the near-zero initial head
        torch.nn.init.normal_(layer.weight)
        torch.nn.init.normal_(layer.bias)
    obs = np.random.default_rng(0).normal(size=(5, 17)).astype(np.float32)
    mean = numpy_mean(actor)
    expected = actor(torch.from_numpy(obs)).detach().numpy()
    got = mean(obs)
    assert got.dtype == np.float32 and got.shape == (5, 6)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        actor.mean[0].weight.add_(1.0)
    np.testing.assert_array_equal(mean(obs), got)  # the weights were copied: π₀ stays frozen


def test_numpy_mean_rejects_another_architecture():
    actor = Actor(3, 2)
    actor.mean[1] = torch.nn.ReLU()
    with pytest.raises(TypeError, match="Tanh"):
        numpy_mean(actor)


def test_rollout_samples_mean_plus_std_times_one_draw_of_torch_noise():
    envs = integrations.make_vector_env(SCRIPTED_ID, 2, seed=0, normalize_obs=False, normalize_reward=False)
    obs, _ = envs.reset(seed=0)
    actor = Actor(2, 1)
    with torch.no_grad():
        actor.log_std.fill_(-0.5)
    buf = Rollout(5, 2, obs_dim=2, act_dim=1)
    torch.manual_seed(3)
    collect_rollout(envs, actor, obs, buf)
    torch.manual_seed(3)
    noise = torch.randn(5, 2, 1)
    with torch.no_grad():
        expected = actor(buf.obs) + np.exp(-0.5) * noise
    torch.testing.assert_close(buf.actions, expected, rtol=1e-5, atol=1e-6)


def test_the_rollout_buffer_is_time_major_float32_with_boolean_endings():
    buf = Rollout(5, 3, 4, 2)
    assert buf.obs.shape == (5, 3, 4) and buf.actions.shape == (5, 3, 2)
    assert buf.obs.dtype == buf.actions.dtype == torch.float32 and not buf.obs.any() and not buf.actions.any()
    assert buf.rewards.shape == buf.terminated.shape == buf.truncated.shape == (5, 3)
    assert buf.rewards.dtype == np.float32 and buf.terminated.dtype == buf.truncated.dtype == np.bool_
    assert not buf.rewards.any() and not buf.terminated.any() and not buf.truncated.any()
    assert buf.final_obs == [] and buf.episode_returns == [] and buf.episode_lengths == []


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Reacher-v5"])  # episodes that terminate; 50-step time limits
def test_the_rollout_steps_its_copies_as_the_stock_sync_vector_env_does(env_id):
    # the reference: Gymnasium's SyncVectorEnv (autoreset SAME_STEP) stepped with the rollout's own actions
    steps, options = 300, env_options(preset("ppo"))
    ours, stock = (integrations.make_vector_env(env_id, 2, seed=3, **options) for _ in range(2))
    obs, stock_obs = ours.reset(seed=3)[0], stock.reset(seed=3)[0]
    torch.manual_seed(0)
    obs_dim, act_dim = obs.shape[1], ours.single_action_space.shape[0]
    buf = Rollout(steps, 2, obs_dim, act_dim)
    next_obs = collect_rollout(ours, Actor(obs_dim, act_dim), obs, buf)
    final_obs, returns, lengths = [], [], []
    for t in range(steps):
        np.testing.assert_array_equal(buf.obs[t].numpy(), stock_obs)
        stock_obs, reward, terminated, truncated, infos = stock.step(buf.actions[t].numpy())
        np.testing.assert_array_equal(buf.rewards[t], reward.astype(np.float32))
        np.testing.assert_array_equal(buf.terminated[t], terminated)
        np.testing.assert_array_equal(buf.truncated[t], truncated)
        for i in np.flatnonzero(infos.get("_final_obs", [])):
            if truncated[i] and not terminated[i]:
                final_obs.append((t, int(i), infos["final_obs"][i]))
            returns.append(float(infos["final_info"]["episode"]["r"][i]))
            lengths.append(int(infos["final_info"]["episode"]["l"][i]))
    np.testing.assert_array_equal(next_obs, stock_obs)
    assert buf.episode_returns == returns and buf.episode_lengths == lengths and len(returns) >= 4
    assert [(t, i) for t, i, _ in buf.final_obs] == [(t, i) for t, i, _ in final_obs]
    for (_, _, ours_final), (_, _, stock_final) in zip(buf.final_obs, final_obs):
        np.testing.assert_array_equal(ours_final, stock_final)
    assert buf.terminated.any() if env_id == "Hopper-v5" else len(final_obs) >= 4
