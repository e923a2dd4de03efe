"""The Stable-Baselines3 integration: GradientTailCallback on SB3's own PPO."""

import copy
import functools
import json

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import A2C, PPO  # noqa: E402
from stable_baselines3.common.buffers import BaseBuffer  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback, CallbackList  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm  # noqa: E402
from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: E402
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor  # noqa: E402

from integrations.sb3 import GradientTailCallback, actor_critic_parameters  # noqa: E402
from robustgrad import GradientTailProbe  # noqa: E402


@pytest.fixture(autouse=True)
def _sb3_log_folder(tmp_path, monkeypatch):
    """SB3's default logger makes a folder per learn() in the system's temp dir: keep it in the test's own."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))


def make_ppo(seed=0, **overrides):
    options = dict(n_steps=128, batch_size=32, n_epochs=2, seed=seed, device="cpu")
    return PPO("MlpPolicy", "InvertedPendulum-v5", **{**options, **overrides})


class Snapshot(BaseCallback):
    """Keeps, at each rollout's end, what the probe sees: the policy's weights, the buffer, the probe's RNG."""

    def __init__(self, probe_callback):
        super().__init__()
        self.probe_callback = probe_callback
        self.states = []
        self.trained = []

    def _on_step(self):
        return True

    def _on_rollout_end(self):
        buffer = self.model.rollout_buffer
        arrays = {name: BaseBuffer.swap_and_flatten(getattr(buffer, name)).copy()
                  for name in ("observations", "actions", "values", "log_probs", "advantages", "returns")}
        self.states.append((copy.deepcopy(self.model.policy.state_dict()), arrays,
                            copy.deepcopy(self.probe_callback._rng.bit_generator.state)))

    def _on_rollout_start(self):  # after the previous rollout's train(): the weights its off-policy report sees
        if self.states:
            self.trained.append(copy.deepcopy(self.model.policy.state_dict()))

    def _on_training_end(self):
        self.trained.append(copy.deepcopy(self.model.policy.state_dict()))


def reference_reports(state, batch_size, rollout, n_directions, trained=None, eps=0.2, eps_vf=None):
    """The callback's measurement redone by hand: SB3's PPO formulas written out, GradientTailProbe directly. With
    ``trained`` (the weights after the rollout's train()), the off-policy one: the same samples, ρ ≠ 1, clipped at
    ``eps``, the values' change from the rollout's clipped at ``eps_vf``."""
    weights, arrays, rng_state = state
    policy = make_ppo(seed=5).policy  # a fresh policy of the same shape, given the weights of the rollout's end
    policy.load_state_dict(weights if trained is None else trained)
    policy.set_training_mode(False)
    rng = np.random.default_rng()
    rng.bit_generator.state = rng_state
    total = len(arrays["advantages"])
    idx = rng.choice(total, size=batch_size, replace=False)
    obs, actions = torch.as_tensor(arrays["observations"][idx]), torch.as_tensor(arrays["actions"][idx])
    old_log_prob = torch.as_tensor(arrays["log_probs"][idx]).flatten()
    adv = torch.as_tensor(arrays["advantages"][idx]).flatten()
    returns = torch.as_tensor(arrays["returns"][idx]).flatten()
    probe = GradientTailProbe(actor_critic_parameters(policy), n_directions=n_directions, seed=rollout)
    values, log_prob, entropy = policy.evaluate_actions(obs, actions)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = torch.exp(log_prob - old_log_prob)
    values = values.flatten()
    if eps_vf is not None:
        old_values = torch.as_tensor(arrays["values"][idx]).flatten()
        values = old_values + (values - old_values).clamp(-eps_vf, eps_vf)
    loss = (-torch.min(adv * ratio, adv * ratio.clamp(1 - eps, 1 + eps)) - 0.0 * entropy
            + 0.5 * (returns - values).pow(2))
    scalars = {"advantage": adv.detach()}  # on-policy: ρ = 1, no ratio statistics
    if trained is not None:
        scalars["ratio"] = ratio.detach()
    reports = probe.measure(loss, scalars=scalars)
    probe.close()
    return reports


class OwnOnPolicy(OnPolicyAlgorithm):
    """An on-policy algorithm of one's own on SB3's base class: no ``normalize_advantage``, no ``clip_range``, a
    ``train()`` that leaves the policy as it is."""

    def __init__(self, n_steps):
        super().__init__(ActorCriticPolicy, "InvertedPendulum-v5", learning_rate=3e-4, n_steps=n_steps, gamma=0.99,
                         gae_lambda=0.95, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, use_sde=False,
                         sde_sample_freq=-1, seed=0, device="cpu")

    def train(self):
        pass


def test_the_callbacks_statistics_equal_the_probe_on_the_same_batch(tmp_path):
    model = make_ppo()
    callback = GradientTailCallback(every=2, batch_size=48, jsonl=tmp_path / "tails.jsonl", n_directions=20, seed=0)
    snapshot = Snapshot(callback)
    model.learn(3 * 128, callback=CallbackList([snapshot, callback]))
    assert [(r["rollout"], r["phase"]) for r in callback.history] == [
        (1, "on-policy"), (1, "on-policy"), (1, "off-policy"), (1, "off-policy"),
        (3, "on-policy"), (3, "on-policy"), (3, "off-policy"), (3, "off-policy")]
    assert [r["network"] for r in callback.history] == ["actor", "critic"] * 4
    lines = [json.loads(line) for line in (tmp_path / "tails.jsonl").read_text().splitlines()]
    assert lines == callback.history
    for rollout in (1, 3):
        reports = reference_reports(snapshot.states[rollout - 1], 48, rollout, 20)
        for network, report in reports.items():
            (got,) = [r for r in callback.history
                      if r["rollout"] == rollout and r["network"] == network and r["phase"] == "on-policy"]
            expected = report.to_dict()
            assert set(got) - {"timesteps", "rollout", "phase", "network"} == set(expected)
            for key, value in expected.items():
                assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
            assert {"kurtosis", "advantage/neg/kurtosis", "advantage/pos/kurtosis"} <= set(got)


def test_the_off_policy_statistics_equal_the_probe_on_the_trained_policy_at_the_models_clip_range():
    """After train(), the same samples under the trained policy, with the model's own (non-default) clip ranges:
    at 0.05 many ratios leave the clip, and those samples' policy gradient is zero; the values' change is clipped at
    0.01. Both are schedules of the progress remaining, as SB3 calls them (constant in value)."""
    model = make_ppo(n_epochs=4, clip_range=lambda progress: 0.05 + 0.0 * progress,
                     clip_range_vf=lambda progress: 0.01 + 0.0 * progress)
    callback = GradientTailCallback(every=1, batch_size=48, n_directions=20, seed=0)
    snapshot = Snapshot(callback)
    model.learn(2 * 128, callback=CallbackList([snapshot, callback]))
    assert len(snapshot.trained) == 2
    for rollout in (1, 2):
        reports = reference_reports(snapshot.states[rollout - 1], 48, rollout, 20,
                                    trained=snapshot.trained[rollout - 1], eps=0.05, eps_vf=0.01)
        for network, report in reports.items():
            (got,) = [r for r in callback.history
                      if r["rollout"] == rollout and r["network"] == network and r["phase"] == "off-policy"]
            for key, value in report.to_dict().items():
                assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
            assert "ratio/kurtosis" in got


def test_the_ratio_statistics_come_from_the_trained_policy_on_the_same_samples():
    """On-policy, ρ = 1 exactly: no ratio statistics there (a constant has no kurtosis). After train(), the same
    samples under the trained policy: ρ spreads, and its kurtosis is defined."""
    model = make_ppo(n_epochs=4)
    callback = GradientTailCallback(every=1, batch_size=64, n_directions=10)
    model.learn(2 * 128, callback=callback)
    on = [r for r in callback.history if r["phase"] == "on-policy" and r["network"] == "actor"]
    off = [r for r in callback.history if r["phase"] == "off-policy" and r["network"] == "actor"]
    assert len(on) == len(off) == 2
    assert not any(key.startswith("ratio/") for r in on for key in r)
    for record in off:
        assert record["ratio/kurtosis"] > 1.0 and record["ratio/grad_over_scalar_kurtosis"] > 1.0
        assert "ratio/pos/count" not in record and record["advantage/neg/count"] > 0  # ρ > 0: no sign split


@pytest.mark.parametrize("robust", [False, True])
def test_the_reports_reach_every_sb3_format_at_sb3s_own_dumps_with_verbose_1(robust, tmp_path, capsys):
    import csv

    from stable_baselines3.common.logger import configure

    model = (_robust if robust else make_ppo)(verbose=1)
    model.set_logger(configure(str(tmp_path), ["stdout", "csv", "tensorboard", "log"]))
    callback = GradientTailCallback(every=1, batch_size=32, n_directions=10)
    model.learn(4 * 128, callback=callback)  # SB3's long tail keys once collided in its stdout writer
    assert "total_timesteps" in capsys.readouterr().out and "tails/" not in (tmp_path / "log.txt").read_text()
    with (tmp_path / "progress.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert [int(row["time/total_timesteps"]) for row in rows] == [128, 256, 384, 512]  # one row per SB3 dump
    on = [r for r in callback.history if r["phase"] == "on-policy" and r["network"] == "actor"]
    off = [r for r in callback.history if r["phase"] == "off-policy" and r["network"] == "actor"]
    assert len(on) == 4 and len(off) == 4
    # SB3 dumps after a rollout and before its train(): each row holds that rollout's on-policy report and the
    # previous rollout's off-policy one (trained in between), as its train/ values are the previous train()'s
    for row, report in zip(rows, on):
        assert float(row["tails/on-policy/actor/kurtosis"]) == pytest.approx(report["kurtosis"], rel=1e-6)
    assert rows[0]["tails/off-policy/actor/kurtosis"] == ""
    for row, report in zip(rows[1:], off):
        assert float(row["tails/off-policy/actor/kurtosis"]) == pytest.approx(report["kurtosis"], rel=1e-6)
        assert row["train/loss"] != ""
    events = list(tmp_path.glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


class LinearFeatures(BaseFeaturesExtractor):
    """A features extractor with parameters (SB3's default, a flatten, has none)."""

    def __init__(self, observation_space, features_dim=6):
        super().__init__(observation_space, features_dim)
        self.linear = torch.nn.Linear(observation_space.shape[0], features_dim)

    def forward(self, observations):
        return torch.tanh(self.linear(observations))


@pytest.mark.parametrize("share", [True, False])
def test_the_actor_critic_split_places_each_features_extractor(share):
    policy = make_ppo(policy_kwargs=dict(features_extractor_class=LinearFeatures,
                                         share_features_extractor=share)).policy
    groups = actor_critic_parameters(policy)
    ids = {name: {id(p) for p in params} for name, params in groups.items()}
    assert sorted(p for params in ids.values() for p in params) == sorted(id(p) for p in policy.parameters())
    pi = {id(p) for p in policy.pi_features_extractor.parameters()}
    vf = {id(p) for p in policy.vf_features_extractor.parameters()}
    assert id(policy.log_std) in ids["actor"] and {id(p) for p in policy.value_net.parameters()} <= ids["critic"]
    if share:  # one extractor for both: its own group
        assert pi == vf == ids["shared"] and not pi & (ids["actor"] | ids["critic"])
    else:
        assert set(groups) == {"actor", "critic"} and pi <= ids["actor"] and vf <= ids["critic"] and not pi & vf


def test_a_rollout_smaller_than_the_batch_is_refused_with_what_to_do():
    model = A2C("MlpPolicy", "InvertedPendulum-v5", seed=0, device="cpu")  # n_steps=5
    with pytest.raises(ValueError, match=r"rollout holds n_steps × n_envs = 5 × 1 = 5 samples, fewer than "
                                         r"batch_size=64: pass n_steps >= 64"):
        model.learn(10, callback=GradientTailCallback())
    two = A2C("MlpPolicy", make_vec_env("InvertedPendulum-v5", n_envs=2, seed=0), seed=0, device="cpu")
    with pytest.raises(ValueError) as info:
        two.learn(10, callback=GradientTailCallback(batch_size=15))
    assert str(info.value) == ("A2C's rollout holds n_steps × n_envs = 5 × 2 = 10 samples, fewer than batch_size=15: "
                               "pass n_steps >= 8 (e.g. A2C(..., n_steps=64)), more envs, or a smaller batch_size "
                               "(>= 8)")


def test_the_callback_measures_the_first_rollout_and_then_every_nth():
    callback = GradientTailCallback(every=3, batch_size=8, n_directions=5)  # 8: the smallest batch allowed
    make_ppo(n_epochs=1).learn(4 * 128, callback=callback)
    assert sorted({r["rollout"] for r in callback.history}) == [1, 4]


@pytest.mark.parametrize("algo", [PPO, A2C])
def test_training_with_and_without_the_callback_is_identical(algo):
    runs = []
    for callback in (None, GradientTailCallback(every=1, batch_size=32, n_directions=10)):
        model = algo("MlpPolicy", "InvertedPendulum-v5", n_steps=64 if algo is PPO else 32, seed=1, device="cpu",
                     **({"batch_size": 32, "n_epochs": 2} if algo is PPO else {}))
        model.learn(3 * model.n_steps, callback=callback)
        runs.append((model.policy.state_dict(), model.policy.optimizer.state_dict(), torch.get_rng_state(),
                     np.random.get_state()[1].copy()))
        if callback is not None:
            assert len(callback.history) == 12  # three rollouts, on- and off-policy, actor and critic
    (weights, opt, torch_rng, np_rng), (weights_cb, opt_cb, torch_rng_cb, np_rng_cb) = runs
    assert all(torch.equal(weights[k], weights_cb[k]) for k in weights)
    for a, b in zip(opt["state"].values(), opt_cb["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))
    assert torch.equal(torch_rng, torch_rng_cb) and np.array_equal(np_rng, np_rng_cb)


def test_the_callback_refuses_an_off_policy_algorithm_and_bad_options():
    from stable_baselines3 import SAC

    with pytest.raises(ValueError, match="every must be an integer >= 1"):
        GradientTailCallback(every=0)
    for bad in (1.5, True, 10.0):
        with pytest.raises(ValueError, match=f"every must be an integer >= 1 .*, got {bad!r}"):
            GradientTailCallback(every=bad)
        with pytest.raises(ValueError, match=f"batch_size must be an integer >= 8 .*, got {bad!r}"):
            GradientTailCallback(batch_size=bad)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 8 .*, got 7"):
        GradientTailCallback(batch_size=7)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 8"):
        GradientTailCallback(batch_size=4)
    model = SAC("MlpPolicy", "InvertedPendulum-v5", learning_starts=10, seed=0, device="cpu")
    with pytest.raises(TypeError, match="on-policy actor-critic algorithms \\(PPO, A2C\\), got SAC"):
        model.learn(20, callback=GradientTailCallback())


def _robust(**overrides):
    from integrations.sb3 import RobustPPO

    options = dict(n_steps=128, batch_size=32, n_epochs=2, seed=0, device="cpu")
    return RobustPPO("MlpPolicy", "InvertedPendulum-v5", **{**options, **overrides})


def _same_weights(a, b, exact=True):
    """The two models' policies hold the same weights: bit for bit, or to float precision (``exact=False``)."""
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        if exact:
            assert torch.equal(x, y), name
        else:
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6, msg=name)


def test_robust_ppo_without_gmom_and_with_sb3s_clips_is_sb3s_ppo_step_for_step():
    sb3 = make_ppo(clip_range_vf=0.3, ent_coef=0.01, target_kl=1e-6)
    sb3.learn(4 * 128)  # each built and trained in turn: the global RNGs are seeded by the constructor
    ours = _robust(gmom=False, clip_range=0.2, clip_range_vf=0.3, max_grad_norm=0.5, ent_coef=0.01, target_kl=1e-6,
                   learning_rate=3e-4)  # SB3's default, not RobustPPO's (Table 1's 8e-5)
    ours.learn(4 * 128)
    _same_weights(sb3, ours)
    assert sb3._n_updates == ours._n_updates < 4 * 2  # target_kl stopped some epochs early, in both
    for key, value in sb3.logger.name_to_value.items():
        assert ours.logger.name_to_value[key] == value, key
    assert ours.logger.name_to_excluded == sb3.logger.name_to_excluded  # n_updates: not to TensorBoard


@pytest.mark.parametrize("clips", [
    dict(clip_range=0.05, clip_range_vf=None, max_grad_norm=0.3, target_kl=None),
    dict(clip_range=0.3, clip_range_vf=0.05, max_grad_norm=10.0, target_kl=0.02),
    # schedules of the progress remaining, as SB3 calls them (constant in value)
    dict(clip_range=lambda progress: 0.1 + 0.0 * progress, clip_range_vf=lambda progress: 0.02 + 0.0 * progress,
         max_grad_norm=0.5, target_kl=None),
    dict(clip_range=float("inf"), clip_range_vf=None, max_grad_norm=0.5, target_kl=None),  # no ratio clip at all
])
def test_robust_ppo_without_gmom_is_sb3s_ppo_at_other_clips(clips):
    sb3 = make_ppo(**clips)
    sb3.learn(3 * 128)
    ours = _robust(gmom=False, learning_rate=3e-4, **clips)
    ours.learn(3 * 128)
    _same_weights(sb3, ours)
    clip = clips["clip_range"]
    clip = clip(1.0) if callable(clip) else clip
    unclipped = {"train/clip_range", "train/clip_fraction"} if clip == float("inf") else set()  # SB3: inf and 0
    assert unclipped or ours.logger.name_to_value["train/clip_range"] == clip
    assert not unclipped & ours.logger.name_to_value.keys()  # no clip, nothing said about one
    for key, value in sb3.logger.name_to_value.items():
        assert key in unclipped or ours.logger.name_to_value[key] == value, key


@pytest.mark.parametrize("clips", [dict(clip_range=0.2, clip_range_vf=0.1, max_grad_norm=None),
                                   dict(clip_range=float("inf"), max_grad_norm=None),
                                   dict(clip_range=float("inf"), max_grad_norm=0.05)])
def test_robust_ppo_with_the_mean_estimator_steps_like_its_plain_backward(clips):
    """The robust path's per-sample loss (policy + ent_coef · entropy + vf_coef · value, each sample's own) averaged
    by the estimator "mean" is the plain path's batch loss: the same weights, to float precision (with SB3's clips,
    with none: RobustPPO's default, and with the aggregated gradient's norm clipped as the plain one's)."""
    settings = dict(ent_coef=0.05, vf_coef=0.7, learning_rate=3e-4, **clips)
    plain = _robust(gmom=False, **settings)
    plain.learn(3 * 128)
    robust = _robust(estimator="mean", **settings)
    robust.learn(3 * 128)
    _same_weights(plain, robust, exact=False)
    assert not torch.equal(plain.policy.log_std, torch.zeros_like(plain.policy.log_std))  # it trained


def test_robust_ppo_steps_with_gmom_on_separate_actor_and_critic_medians():
    from robustgrad import RobustOptimizer

    model = _robust()
    optimizer = model.policy.optimizer
    assert isinstance(optimizer, RobustOptimizer) and optimizer.estimator == "gmom"
    assert optimizer.scope == "group" and optimizer.num_blocks == 8
    groups = actor_critic_parameters(model.policy)
    assert [len(g["params"]) for g in optimizer.param_groups] == [len(groups["actor"]), len(groups["critic"])]
    assert model.max_grad_norm == float("inf") and model.clip_range_vf is None  # no clip: an infinite one
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(2 * 128)
    assert all(not torch.equal(p, q) for p, q in zip(model.policy.parameters(), before))
    assert _robust(scope="all").policy.optimizer.scope == "all"


@pytest.mark.parametrize("groups, count", [
    (dict(), 2),  # actor and critic
    (dict(scope="all"), 1),
    (dict(policy_kwargs=dict(features_extractor_class=LinearFeatures, share_features_extractor=True)), 3),  # shared
])
def test_robust_ppo_save_and_load_round_trip_its_gmom_state(tmp_path, groups, count):
    model = _robust(n_epochs=1, inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9),  # stateful blocks
                    **groups)
    assert len(model.policy.optimizer.param_groups) == count
    model.learn(2 * 128)
    model.save(tmp_path / "robust")
    loaded = type(model).load(tmp_path / "robust", device="cpu")
    saved, restored = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert restored["num_blocks"] == 8 and len(restored["inner"]) == len(saved["inner"]) == 8
    assert all(inner["state"] for inner in saved["inner"])  # momentum buffers: a real inner state
    for a, b in zip(saved["inner"], restored["inner"]):
        for key, state in a["state"].items():
            assert torch.equal(state["momentum_buffer"], b["state"][key]["momentum_buffer"])
    assert restored["outer"]["param_groups"] == saved["outer"]["param_groups"]
    for key, state in saved["outer"]["state"].items():
        assert all(torch.equal(state[k], restored["outer"]["state"][key][k]) for k in state)
    for a, b in zip(model.policy.parameters(), loaded.policy.parameters()):
        assert torch.equal(a, b)
    loaded.set_env(model.get_env())
    loaded.learn(128, reset_num_timesteps=False)


def test_robust_ppo_set_parameters_reads_a_saved_file(tmp_path):
    model = _robust(n_epochs=1, inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9))
    model.learn(2 * 128)
    model.save(tmp_path / "robust.zip")
    fresh = _robust(n_epochs=1, inner=functools.partial(torch.optim.SGD, lr=1.0, momentum=0.9), seed=7)
    fresh.policy.optimizer.param_groups[1]["estimator"] = "mean"  # the critic's override, set by hand
    fresh.set_parameters(str(tmp_path / "robust.zip"))
    assert [group.get("estimator") for group in fresh.policy.optimizer.param_groups] == [None, "mean"]  # kept
    for a, b in zip(model.policy.parameters(), fresh.policy.parameters()):
        assert torch.equal(a, b)
    saved, restored = model.policy.optimizer.state_dict(), fresh.policy.optimizer.state_dict()
    for a, b in zip(saved["inner"], restored["inner"]):
        assert a["state"].keys() == b["state"].keys() and a["state"]
        for key, state in a["state"].items():
            assert torch.equal(state["momentum_buffer"], b["state"][key]["momentum_buffer"])


def test_robust_ppo_set_parameters_matches_names_as_sb3s_ppo_does():
    """``exact_match=True`` (SB3's default) refuses a dict without the optimizer's state, as SB3's PPO does;
    ``exact_match=False`` loads what is there."""
    partial = {key: value for key, value in _robust(seed=7).get_parameters().items() if key != "policy.optimizer"}
    for model in (make_ppo(), _robust()):
        with pytest.raises(ValueError, match="Names of parameters do not match"):
            model.set_parameters(partial)
        model.set_parameters(partial, exact_match=False)
        for name, value in partial["policy"].items():
            assert torch.equal(model.policy.state_dict()[name], value), name


def test_robust_ppo_refuses_blocks_larger_than_the_minibatch_and_an_unknown_scope():
    with pytest.raises(ValueError) as info:
        _robust(batch_size=4)
    assert str(info.value) == ("batch_size=4 is smaller than num_blocks=8: each block needs a sample; pass "
                               "batch_size >= 8 or num_blocks <= 4")  # no advice about n_steps, which is not at fault
    with pytest.raises(ValueError, match="batch_size=64 is smaller than num_blocks=128"):
        _robust(num_blocks=128, batch_size=64)
    with pytest.raises(ValueError, match="scope must be 'group'"):
        _robust(scope="tensor")


@pytest.mark.slow
def test_robust_ppo_learns_inverted_pendulum_within_50k_steps():
    from stable_baselines3.common.evaluation import evaluate_policy

    model = _robust(n_steps=1024, batch_size=64, n_epochs=10, learning_rate=3e-4, seed=1)
    model.learn(50_000)
    mean_return, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=10, deterministic=True)
    assert mean_return >= 500


def test_sb3s_gaussian_log_std_takes_the_fast_path_in_gmom_and_in_the_probe():
    from integrations.sb3 import loss_terms, rollout_minibatch

    model = _robust(n_epochs=1)
    model.learn(128)
    optimizer = model.policy.optimizer
    optimizer.diagnostics = True
    model.train()
    routes = optimizer._engine.last_routes
    assert routes[model.policy.log_std] in ("factors", "broadcast") and "exact" not in routes.values()
    assert {info.path for info in optimizer.last_step} <= {"compiled", "gram"}
    probe = GradientTailProbe(actor_critic_parameters(model.policy), n_directions=10)
    data = rollout_minibatch(model.rollout_buffer, 64, np.random.default_rng(0))
    terms = loss_terms(model, data, None, None)
    probe.measure(terms.total(0.0, 0.5), scalars={"advantage": terms.advantages})
    assert probe._engine.last_routes[model.policy.log_std] == "broadcast"
    assert "exact" not in probe._engine.last_routes.values()
    probe.close()


def test_a_saved_robust_ppo_loads_in_stock_sb3_ppo_and_acts_the_same(tmp_path):
    model = _robust(n_epochs=1)
    model.policy.optimizer.param_groups[0]["estimator"] = "mean"  # an override by hand: not a key of SB3's Adam
    model.learn(2 * 128)
    model.save(tmp_path / "robust.zip")
    stock = PPO.load(tmp_path / "robust.zip", device="cpu")
    assert type(stock.policy.optimizer) is torch.optim.Adam
    (group,) = stock.policy.optimizer.param_groups  # as saved: a group's keys are the file's
    assert group.keys() == make_ppo().policy.optimizer.param_groups[0].keys()
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    assert np.array_equal(stock.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    # the outer Adam's moments reached SB3's own optimizer, parameter by parameter
    ours = model.policy.optimizer.optimizer
    for p, q in zip(model.policy.parameters(), stock.policy.parameters()):
        assert torch.equal(ours.state[p]["exp_avg"], stock.policy.optimizer.state[q]["exp_avg"])
    # and stock SB3 continues training it (rl-zoo's -i): its clips at infinity change nothing
    stock.set_env(make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0))
    before = [p.detach().clone() for p in stock.policy.parameters()]
    stock.learn(2 * 128, reset_num_timesteps=False)
    after = list(stock.policy.parameters())
    assert all(torch.isfinite(p).all() and not torch.equal(p, q) for p, q in zip(after, before))
    assert stock.logger.name_to_value["train/clip_fraction"] == 0.0


def test_robust_ppo_defaults_and_checks():
    model = _robust()
    assert model.learning_rate == 8e-5  # Table 1's, not SB3's 3e-4
    with pytest.raises(ValueError, match="inner_lr must be a finite number > 0"):
        _robust(inner_lr=-1)
    with pytest.raises(ValueError, match=r"a minibatch of 2 samples \(n_steps × n_envs = 514 in minibatches of "
                                         r"batch_size=64: the last one holds the rest\) is smaller than num_blocks=8"):
        _robust(n_steps=514, batch_size=64)
    with pytest.raises(ValueError, match="estimator must be one of"):
        _robust(estimator="median")
    with pytest.raises(ValueError, match="with inner=..., give the lr in the factory"):
        _robust(inner=torch.optim.SGD, inner_lr=0.5)


def test_robust_ppo_hands_every_option_to_its_robust_optimizer():
    model = _robust(estimator="trimmed-mean", trim=2, num_blocks=6, max_iter=7, clip_factor=3.0, inner_lr=0.5,
                    batch_size=8)
    optimizer = model.policy.optimizer
    assert (optimizer.estimator, optimizer.num_blocks, optimizer.trim, optimizer.max_iter, optimizer.clip_factor) == (
        "trimmed-mean", 6, 2, 7, 3.0)
    assert optimizer.optimizer.defaults["eps"] == model.policy.optimizer_kwargs["eps"] == 1e-5  # SB3's Adam
    model.learn(128)
    assert {group["lr"] for inner in optimizer.state_dict()["inner"] for group in inner["param_groups"]} == {0.5}
    default = _robust()
    assert (default.trim, default.max_iter) == (1, 100)  # RobustOptimizer's own defaults
    assert _robust(num_blocks=4, batch_size=4).policy.optimizer.num_blocks == 4  # as many samples as blocks
    everything = _robust(scope="all").policy
    assert [len(group["params"]) for group in everything.optimizer.param_groups] == [
        len(list(everything.parameters()))]
    for bad in (0, True):
        with pytest.raises(ValueError, match="inner_lr must be a finite number > 0"):
            _robust(inner_lr=bad)


@pytest.mark.parametrize("estimator", ["clipped-mean", "coordinate-median"])
def test_robust_ppo_takes_the_other_estimators(estimator):
    model = _robust(estimator=estimator, n_epochs=1)
    assert model.policy.optimizer.estimator == estimator
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(128)
    assert all(not torch.equal(p, q) for p, q in zip(model.policy.parameters(), before))


def test_robust_ppo_takes_any_option_of_the_estimators_table_by_name_and_keeps_it_through_save_and_load(tmp_path):
    from integrations.sb3 import RobustPPO

    model = _robust(estimator="huber", huber_k=0.9, n_epochs=1)
    assert model.policy.optimizer.estimator == "huber"
    assert model.policy.optimizer.estimator_options["huber_k"] == 0.9
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(128)
    assert all(not torch.equal(p, q) for p, q in zip(model.policy.parameters(), before))
    model.save(tmp_path / "huber.zip")
    loaded = RobustPPO.load(tmp_path / "huber.zip", device="cpu")
    assert (loaded.policy.optimizer.estimator, loaded.policy.optimizer.estimator_options["huber_k"]) == ("huber", 0.9)


def test_robust_ppo_without_gmom_is_sb3s_ppo_on_discrete_actions():
    """CartPole's actions are indices (SB3 stores them as floats [N, 1]; the loss needs them long and flat), and
    its categorical policy has no log-std: no ``train/std`` in the logs, as in SB3's."""
    from integrations.sb3 import RobustPPO

    options = dict(n_steps=128, batch_size=32, n_epochs=2, seed=0, device="cpu", ent_coef=0.01)
    sb3 = PPO("MlpPolicy", "CartPole-v1", **options)
    sb3.learn(3 * 128)
    ours = RobustPPO("MlpPolicy", "CartPole-v1", gmom=False, clip_range=0.2, max_grad_norm=0.5, learning_rate=3e-4,
                     **options)
    ours.learn(3 * 128)
    _same_weights(sb3, ours)
    assert set(ours.logger.name_to_value) == set(sb3.logger.name_to_value)
    assert "train/std" not in sb3.logger.name_to_value
    for key, value in sb3.logger.name_to_value.items():
        assert ours.logger.name_to_value[key] == value, key


def test_the_robust_path_and_the_actor_critic_split_on_discrete_actions():
    from integrations.sb3 import RobustPPO

    options = dict(n_steps=128, batch_size=32, n_epochs=1, seed=0, device="cpu", learning_rate=3e-4)
    plain = RobustPPO("MlpPolicy", "CartPole-v1", gmom=False, **options)
    plain.learn(2 * 128)
    robust = RobustPPO("MlpPolicy", "CartPole-v1", estimator="mean", **options)
    robust.learn(2 * 128)
    _same_weights(plain, robust, exact=False)
    groups = actor_critic_parameters(robust.policy)  # no log_std: the actor is its MLP and action head
    assert set(groups) == {"actor", "critic"}
    policy = robust.policy
    assert [id(p) for p in groups["actor"]] == [id(p) for m in (policy.mlp_extractor.policy_net, policy.action_net)
                                                for p in m.parameters()]


def test_loss_terms_normalise_the_advantages_only_where_sb3_does():
    """A2C's default takes the advantages as they are, ``normalize_advantage=True`` centres and scales them over
    the minibatch (unbiased std, + 1e-8), and a minibatch of one sample is left alone (SB3's rule)."""
    from integrations.sb3 import loss_terms, rollout_minibatch

    for normalize in (False, True):
        model = A2C("MlpPolicy", "InvertedPendulum-v5", n_steps=32, seed=0, device="cpu",
                    normalize_advantage=normalize)
        model.learn(32)
        data = rollout_minibatch(model.rollout_buffer, 32, np.random.default_rng(0))
        raw = data.advantages.numpy().astype(np.float64)
        expected = (raw - raw.mean()) / (raw.std(ddof=1) + 1e-8) if normalize else raw
        terms = loss_terms(model, data, None, None)
        np.testing.assert_allclose(terms.advantages.numpy(), expected, rtol=1e-5, atol=1e-6)
        with torch.no_grad():  # the rollout's policy was trained since: ρ ≠ 1
            _, log_prob, _ = model.policy.evaluate_actions(data.observations, data.actions)
        ratio = np.exp(log_prob.numpy().astype(np.float64) - data.old_log_prob.numpy())
        np.testing.assert_allclose(terms.policy.detach().numpy(), -expected * ratio, rtol=1e-5, atol=1e-6)
        single = rollout_minibatch(model.rollout_buffer, 1, np.random.default_rng(0))
        assert torch.equal(loss_terms(model, single, None, None).advantages, single.advantages)
        pair = rollout_minibatch(model.rollout_buffer, 2, np.random.default_rng(0))
        expected = pair.advantages - pair.advantages.mean()
        expected = expected / (pair.advantages.std() + 1e-8) if normalize else pair.advantages  # two: ±1/√2
        torch.testing.assert_close(loss_terms(model, pair, None, None).advantages, expected)
        close = pair._replace(advantages=torch.tensor([0.0, 1e-7]))  # std 7.1e-8: the 1e-8 is 12 % of it
        expected = np.array([-0.5e-7, 0.5e-7]) / (np.std([0.0, 1e-7], ddof=1) + 1e-8) if normalize else [0.0, 1e-7]
        np.testing.assert_allclose(loss_terms(model, close, None, None).advantages.numpy(), expected, rtol=1e-5)
    own = OwnOnPolicy(n_steps=32)
    own.learn(32)
    data = rollout_minibatch(own.rollout_buffer, 32, np.random.default_rng(0))
    assert torch.equal(loss_terms(own, data, None, None).advantages, data.advantages)  # no normalize_advantage


def test_the_callback_probes_an_on_policy_algorithm_of_ones_own():
    callback = GradientTailCallback(every=1, batch_size=32, n_directions=10)
    OwnOnPolicy(n_steps=32).learn(2 * 32, callback=callback)
    assert [(r["rollout"], r["phase"]) for r in callback.history] == [
        (1, "on-policy"), (1, "on-policy"), (1, "off-policy"), (1, "off-policy"),
        (2, "on-policy"), (2, "on-policy"), (2, "off-policy"), (2, "off-policy")]


def test_robust_ppo_without_gmom_is_sb3s_ppo_where_the_entropy_has_no_closed_form():
    """A tanh-squashed gSDE policy's distribution has no entropy (None): SB3 takes E[log π] instead."""
    settings = dict(use_sde=True, policy_kwargs=dict(squash_output=True), ent_coef=0.05)
    sb3 = make_ppo(**settings)
    sb3.learn(3 * 128)
    ours = _robust(gmom=False, clip_range=0.2, max_grad_norm=0.5, learning_rate=3e-4, **settings)
    ours.learn(3 * 128)
    _same_weights(sb3, ours)
    assert ours.logger.name_to_value["train/entropy_loss"] == sb3.logger.name_to_value["train/entropy_loss"]


def test_the_callbacks_defaults_are_seed_0_and_100_directions():
    histories = []
    for callback in (GradientTailCallback(), GradientTailCallback(seed=0, n_directions=100)):
        make_ppo(n_epochs=1).learn(128, callback=callback)
        histories.append(callback.history)
    assert histories[0] == histories[1] and len(histories[0]) == 4
    other = GradientTailCallback(seed=1, n_directions=100)
    make_ppo(n_epochs=1).learn(128, callback=other)
    assert other.history != histories[0]  # the seed reaches the draws
    default = GradientTailCallback(batch_size=8, n_directions=5)
    make_ppo(n_steps=8, batch_size=8, n_epochs=1).learn(12 * 8, callback=default)
    assert sorted({r["rollout"] for r in default.history}) == [1, 11]  # every 10th rollout by default


def test_the_callback_refuses_a_policy_that_is_not_an_actor_critic():
    model = make_ppo()
    model.policy = torch.nn.Linear(4, 1)
    callback = GradientTailCallback()
    with pytest.raises(TypeError) as info:
        callback.init_callback(model)
    assert str(info.value) == "GradientTailCallback probes SB3's on-policy actor-critic algorithms (PPO, A2C), got PPO"


def test_a_robust_save_loads_into_robust_ppo_without_gmom(tmp_path):
    """``gmom=False`` is SB3's Adam: it reads the outer optimizer's state of a robust save and leaves the inner
    state beside it unread."""
    from integrations.sb3 import RobustPPO

    model = _robust(n_epochs=1)
    model.learn(2 * 128)
    model.save(tmp_path / "robust.zip")
    plain = _robust(gmom=False, seed=3)
    plain.set_parameters(str(tmp_path / "robust.zip"))
    assert type(plain.policy.optimizer) is torch.optim.Adam
    outer = model.policy.optimizer.optimizer
    for p, q in zip(model.policy.parameters(), plain.policy.parameters()):
        assert torch.equal(p, q)
        assert torch.equal(outer.state[p]["exp_avg_sq"], plain.policy.optimizer.state[q]["exp_avg_sq"])
    loaded = RobustPPO.load(tmp_path / "robust.zip", device="cpu", gmom=False)
    assert type(loaded.policy.optimizer) is torch.optim.Adam


def test_robust_ppo_explains_a_bad_inner_lr_in_full():
    for bad in (float("nan"), "1"):
        with pytest.raises(ValueError) as info:
            _robust(inner_lr=bad)
        assert str(info.value) == (f"inner_lr must be a finite number > 0 (the per-block SGD's learning rate), got "
                                   f"{bad!r}")
    with pytest.raises(ValueError) as info:
        _robust(inner=torch.optim.SGD, inner_lr=0.5)
    assert str(info.value) == "inner_lr sets the default per-block SGD; with inner=..., give the lr in the factory"


def test_robust_ppo_takes_sb3s_positional_arguments_in_sb3s_order():
    from integrations.sb3 import RobustPPO

    model = RobustPPO("MlpPolicy", "InvertedPendulum-v5", 1e-3, 256, 32, 3, device="cpu")
    assert (model.learning_rate, model.n_steps, model.batch_size, model.n_epochs) == (1e-3, 256, 32, 3)
    assert model.max_grad_norm == float("inf") and model.clip_range(1.0) == float("inf")  # still no clips
    clipped = RobustPPO("MlpPolicy", "InvertedPendulum-v5", 1e-3, 256, 32, 3, 0.99, 0.95, 0.2, device="cpu")
    assert clipped.clip_range(1.0) == 0.2  # SB3's position of clip_range
    with pytest.raises(TypeError, match="multiple values for argument 'n_steps'"):
        RobustPPO("MlpPolicy", "InvertedPendulum-v5", 1e-3, 256, n_steps=128, device="cpu")


def test_robust_ppo_fine_tunes_a_stock_ppo_model(tmp_path):
    from integrations.sb3 import RobustPPO
    from robustgrad import RobustOptimizer

    stock = make_ppo()
    stock.learn(2 * 128)
    stock.save(tmp_path / "ppo.zip")
    model = RobustPPO.load(tmp_path / "ppo.zip", env=make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0),
                           device="cpu")
    optimizer = model.policy.optimizer
    assert isinstance(optimizer, RobustOptimizer) and optimizer.estimator == "gmom"
    for p, q in zip(stock.policy.parameters(), model.policy.parameters()):  # the weights and Adam's moments
        assert torch.equal(p, q)
        assert torch.equal(stock.policy.optimizer.state[p]["exp_avg"], optimizer.optimizer.state[q]["exp_avg"])
    assert model.clip_range(1.0) == 0.2 and model.max_grad_norm == 0.5  # the clips it was saved with
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(2 * 128, reset_num_timesteps=False)
    assert all(not torch.equal(p, q) for p, q in zip(model.policy.parameters(), before))


def test_the_off_policy_report_takes_the_clip_schedules_value_at_the_trained_rollouts_progress():
    """Schedules that move (SB3 calls them with the progress remaining, 1 → 0): after rollout k of 2, train() ran at
    progress 1 − k/2 and the off-policy report must clip at the schedules' values there (0.12 and 0.055, then
    0.02 and 0.005), not at their start."""
    def clip(progress):
        return 0.02 + 0.2 * progress

    def clip_vf(progress):
        return 0.005 + 0.1 * progress

    model = make_ppo(n_epochs=4, clip_range=clip, clip_range_vf=clip_vf)
    callback = GradientTailCallback(every=1, batch_size=48, n_directions=20, seed=0)
    snapshot = Snapshot(callback)
    model.learn(2 * 128, callback=CallbackList([snapshot, callback]))
    for rollout, progress in ((1, 0.5), (2, 0.0)):
        reports = reference_reports(snapshot.states[rollout - 1], 48, rollout, 20, trained=snapshot.trained[rollout - 1],
                                    eps=clip(progress), eps_vf=clip_vf(progress))
        start = reference_reports(snapshot.states[rollout - 1], 48, rollout, 20, trained=snapshot.trained[rollout - 1],
                                  eps=clip(1.0), eps_vf=clip_vf(1.0))
        for network, report in reports.items():
            (got,) = [r for r in callback.history
                      if r["rollout"] == rollout and r["network"] == network and r["phase"] == "off-policy"]
            for key, value in report.to_dict().items():
                assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), (rollout, network, key)
        assert start["actor"].kurtosis != pytest.approx(reports["actor"].kurtosis, rel=1e-6)  # the test can tell
