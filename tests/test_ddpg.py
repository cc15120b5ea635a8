"""The DDPG building blocks: replay buffer, noise, networks, soft updates, config and agent."""

import dataclasses

import numpy as np
import pytest
import torch

import reacher_lib as rl


def transitions(arms, start=0, obs_size=3, action_size=2):
    """Transitions whose every entry is its global index, so tests can see which ones were kept."""
    ids = np.arange(start, start + arms, dtype=np.float32)
    return (np.repeat(ids[:, None], obs_size, 1), np.repeat(ids[:, None], action_size, 1), ids,
            np.repeat(ids[:, None], obs_size, 1) + 0.5, np.zeros(arms), np.full(arms, 0.99))


# -- replay buffer -----------------------------------------------------------------------------


def test_buffer_stores_a_batch_of_arms_per_add():
    buffer = rl.ReplayBuffer(100, 3, 2, seed=0)
    buffer.add(*transitions(20))
    buffer.add(*transitions(20, start=20))
    assert len(buffer) == 40
    np.testing.assert_array_equal(buffer.rewards[:40], np.arange(40))


def test_buffer_wraps_around_and_keeps_the_newest():
    buffer = rl.ReplayBuffer(50, 3, 2, seed=0)
    for k in range(4):  # 80 transitions into 50 places
        buffer.add(*transitions(20, start=20 * k))
    assert len(buffer) == 50
    assert sorted(buffer.rewards.tolist()) == list(range(30, 80))
    batch = buffer.sample(50)
    assert batch.rewards.min() >= 30  # nothing older survives


def test_buffer_samples_float32_tensors_of_stored_transitions():
    buffer = rl.ReplayBuffer(100, 3, 2, seed=0)
    buffer.add(*transitions(80))
    batch = buffer.sample(64)
    assert isinstance(batch, rl.Batch)
    shapes = {"obs": (64, 3), "actions": (64, 2), "rewards": (64,), "next_obs": (64, 3), "terminated": (64,)}
    for name, shape in shapes.items():
        tensor = getattr(batch, name)
        assert isinstance(tensor, torch.Tensor) and tensor.dtype == torch.float32 and tuple(tensor.shape) == shape
    # every row is one whole transition, not a mix of several
    torch.testing.assert_close(batch.obs[:, 0], batch.rewards)
    torch.testing.assert_close(batch.next_obs[:, 0], batch.rewards + 0.5)


def test_buffer_keeps_the_terminated_flag_apart_from_truncation():
    buffer = rl.ReplayBuffer(10, 3, 2, seed=0)
    obs, actions, rewards, next_obs, _, discounts = transitions(2)
    buffer.add(obs, actions, rewards, next_obs, np.array([True, False]), discounts)
    assert buffer.terminated[:2].tolist() == [1.0, 0.0]


def test_buffer_sampling_is_seeded():
    a, b = rl.ReplayBuffer(100, 3, 2, seed=1), rl.ReplayBuffer(100, 3, 2, seed=1)
    for buffer in (a, b):
        buffer.add(*transitions(50))
    torch.testing.assert_close(a.sample(32).rewards, b.sample(32).rewards)


def test_buffer_says_where_the_next_add_writes_and_draws_as_sample_does():
    """What the overlapped loop needs to learn before a step is stored: where it will go, and a
    minibatch drawn from the buffer as it will be, exactly as `sample` would draw it then."""
    buffer, twin = rl.ReplayBuffer(50, 3, 2, seed=3), rl.ReplayBuffer(50, 3, 2, seed=3)
    for k in range(3):
        slots, size = buffer.next_slots(20)
        assert slots.tolist() == [(20 * k + i) % 50 for i in range(20)] and size == min(20 * (k + 1), 50)
        for b in (buffer, twin):
            b.add(*transitions(20, start=20 * k))
        np.testing.assert_array_equal(buffer.rewards[slots], np.arange(20 * k, 20 * k + 20))
    index = buffer.draw(16, size)
    torch.testing.assert_close(buffer.gather(index).rewards, twin.sample(16).rewards)


def test_buffer_refuses_to_sample_more_than_it_holds():
    buffer = rl.ReplayBuffer(100, 3, 2)
    buffer.add(*transitions(5))
    with pytest.raises(ValueError, match="holds 5"):
        buffer.sample(6)


def test_buffer_rejects_mismatched_shapes():
    buffer = rl.ReplayBuffer(100, 3, 2)
    obs, actions, rewards, next_obs, terminated, discounts = transitions(4)
    with pytest.raises(ValueError, match="actions must have shape \\(4, 2\\)"):
        buffer.add(obs, actions[:3], rewards, next_obs, terminated, discounts)
    with pytest.raises(ValueError, match="obs"):
        buffer.add(obs[:, :2], actions, rewards, next_obs, terminated, discounts)
    with pytest.raises(ValueError, match="discounts"):
        buffer.add(obs, actions, rewards, next_obs, terminated, discounts[:3])
    assert len(buffer) == 0  # nothing half-written
    with pytest.raises(ValueError, match="capacity"):
        rl.ReplayBuffer(0, 3, 2)


# -- noise -------------------------------------------------------------------------------------


def test_ou_noise_has_mean_zero_and_the_stationary_spread():
    noise = rl.OUNoise((20, 4), theta=0.15, sigma=0.2, seed=0)
    samples = np.array([noise.sample() for _ in range(5000)])[500:]
    assert abs(samples.mean()) < 0.05  # the course code's uniform draws drift to about +0.67 here
    expected = 0.2 / np.sqrt(1 - 0.85**2)
    assert samples.std() == pytest.approx(expected, rel=0.1)


def test_ou_noise_is_independent_per_arm_and_action():
    noise = rl.OUNoise((20, 4), seed=0)
    samples = np.array([noise.sample() for _ in range(3000)]).reshape(3000, 80)
    corr = np.corrcoef(samples.T)
    off_diagonal = corr[~np.eye(80, dtype=bool)]
    assert np.abs(off_diagonal).max() < 0.3
    assert not np.allclose(samples[:, 0], samples[:, 4])  # arm 0 and arm 1 differ


def test_ou_noise_is_correlated_in_time_and_gaussian_is_not():
    ou_noise, gauss = rl.OUNoise((2000,), seed=1), rl.GaussianNoise((2000,), sigma=0.2, seed=1)
    a, b = ou_noise.sample(), ou_noise.sample()
    assert np.corrcoef(a, b)[0, 1] > 0.5
    a, b = gauss.sample(), gauss.sample()
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.1
    assert a.std() == pytest.approx(0.2, rel=0.1)


def test_ou_noise_repeats_from_its_seed_resets_to_zero_and_refuses_a_zero_theta():
    a, b = rl.OUNoise((3, 4), seed=5), rl.OUNoise((3, 4), seed=5)
    np.testing.assert_array_equal(a.sample(), b.sample())
    a.reset()
    np.testing.assert_array_equal(a.state, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="theta"):
        rl.OUNoise((2,), theta=0)


# -- networks ----------------------------------------------------------------------------------


def test_actor_outputs_actions_in_range_and_starts_near_zero():
    actor = rl.Actor(33, 4, hidden=(64, 32), seed=0)
    out = actor(torch.randn(100, 33) * 10)
    assert out.shape == (100, 4)
    assert out.abs().max() <= 1.0
    assert actor(torch.randn(100, 33)).abs().max() < 0.1  # final layer uniform +-3e-3


def test_critic_joins_the_action_after_the_first_layer():
    critic = rl.Critic(33, 4, hidden=(64, 32), seed=0)
    assert critic(torch.randn(10, 33), torch.randn(10, 4)).shape == (10, 1)
    first, second = critic.hidden
    assert first.in_features == 33 and second.in_features == 64 + 4


def test_initialisation_uses_the_fan_in():
    actor = rl.Actor(33, 4, hidden=(400, 300), seed=0)
    first, second = actor.hidden
    # the course code used the layer's output size: bounds 1/sqrt(400) and 1/sqrt(300)
    assert first.weight.abs().max().item() == pytest.approx(1 / np.sqrt(33), rel=0.02)
    assert second.weight.abs().max().item() == pytest.approx(1 / np.sqrt(400), rel=0.02)
    assert actor.out.weight.abs().max() <= 3e-3


def test_networks_are_seeded_and_leave_the_global_generator_alone():
    torch.manual_seed(0)
    before = torch.random.get_rng_state()
    a, b = rl.Actor(33, 4, seed=3), rl.Actor(33, 4, seed=3)
    assert torch.equal(torch.random.get_rng_state(), before)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)
    c = rl.Actor(33, 4, seed=4)
    assert not torch.equal(a.out.weight, c.out.weight)


def test_batch_norm_puts_batchnorm_layers_in_both_networks_and_keeps_their_shapes():
    actor = rl.Actor(33, 4, hidden=(32, 32), batch_norm=True, seed=0)
    critic = rl.Critic(33, 4, hidden=(32, 32), batch_norm=True, seed=0)
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in actor.modules())
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in critic.modules())
    assert critic(torch.randn(8, 33), actor(torch.randn(8, 33))).shape == (8, 1)


def test_critic_layer_norm_normalises_each_hidden_layer_and_leaves_the_other_weights_as_without_it():
    plain = rl.Critic(33, 4, hidden=(32, 16), seed=0)
    normed = rl.Critic(33, 4, hidden=(32, 16), seed=0, layer_norm=True)
    assert [m.normalized_shape for m in normed.modules() if isinstance(m, torch.nn.LayerNorm)] == [(32,), (16,)]
    plain_weights = dict(plain.named_parameters())
    assert all(torch.equal(p, plain_weights[name]) for name, p in normed.named_parameters() if "layer_norms" not in name)
    features = []
    normed.layer_norms[1].register_forward_hook(lambda module, inputs, output: features.append(output))
    obs, actions = 100 * torch.randn(64, 33), torch.rand(64, 4) * 2 - 1
    assert normed(obs, actions).shape == (64, 1)
    torch.testing.assert_close(features[0].mean(dim=1), torch.zeros(64), atol=1e-5, rtol=0)  # each sample's features
    torch.testing.assert_close(features[0].std(dim=1, unbiased=False), torch.ones(64), atol=1e-3, rtol=0)
    agent = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(critic_layer_norm=True, twin_critics=True), seed=0)
    assert all(c.layer_norms is not None for c in [*agent.critics, *agent.critic_targets])
    assert agent.actor_local.norms is None and rl.DDPGAgent(33, 4, 2, seed=0).critics[0].layer_norms is None
    with pytest.raises(ValueError, match="critic_layer_norm"):
        rl.DDPGConfig(critic_layer_norm="yes")


# -- soft updates ------------------------------------------------------------------------------


def test_soft_update_is_polyak_averaging_in_place():
    local, target = rl.Actor(5, 2, hidden=(4,), seed=0), rl.Actor(5, 2, hidden=(4,), seed=1)
    before = [p.clone() for p in target.parameters()]
    local_before = [p.clone() for p in local.parameters()]
    rl.soft_update(local=local, target=target, tau=0.1)
    for t, b, l in zip(target.parameters(), before, local.parameters()):
        torch.testing.assert_close(t, 0.1 * l + 0.9 * b)
        assert t.grad_fn is None
    for l, lb in zip(local.parameters(), local_before):
        assert torch.equal(l, lb)  # the local network is untouched


def test_hard_update_copies_and_soft_update_with_tau_zero_does_nothing():
    local, target = rl.Critic(5, 2, hidden=(4, 3), seed=0), rl.Critic(5, 2, hidden=(4, 3), seed=1)
    before = [p.clone() for p in target.parameters()]
    rl.soft_update(local, target, 0.0)
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), before))
    rl.hard_update(local=local, target=target)
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), local.parameters()))
    with pytest.raises(ValueError, match="tau"):
        rl.soft_update(local, target, 1.5)


# -- config ------------------------------------------------------------------------------------


def test_every_config_field_has_a_docstring():
    import inspect
    source = inspect.getsource(rl.DDPGConfig)
    for field in dataclasses.fields(rl.DDPGConfig):
        line = next(i for i, text in enumerate(source.splitlines()) if text.strip().startswith(field.name + ":"))
        assert source.splitlines()[line + 1].strip().startswith('"""'), field.name
        doc = source.splitlines()[line + 1].strip().strip('"').split(".")[0]  # its first sentence, or line
        assert f"{field.name} ({field.default!r}): {doc}" in " ".join(rl.DDPGConfig.__doc__.split()), field.name


@pytest.mark.parametrize("field, value", [("gamma", 1.5), ("tau", 0.0), ("batch_size", 0), ("lr_actor", -1e-3),
                                          ("noise", "uniform"), ("learn_every", 2.5), ("actor_hidden", ()),
                                          ("noise_decay", 0.0), ("grad_clip", 0.0), ("warmup_steps", -1),
                                          ("action_l2", -0.1)])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"DDPGConfig.{field}"):
        rl.DDPGConfig(**{field: value})


# -- agent -------------------------------------------------------------------------------------

SMALL = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=16, buffer_size=1000, warmup_steps=0)


def test_agent_acts_for_all_arms_within_range():
    agent = rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL), seed=0)
    agent.reset()
    obs = np.random.default_rng(0).normal(size=(20, 33)) * 10
    for explore in (True, False):
        actions = agent.act(obs, explore=explore)
        assert actions.shape == (20, 4) and np.abs(actions).max() <= 1.0
    with pytest.raises(ValueError, match="33"):
        agent.act(np.zeros((20, 30)))


def test_agent_noise_is_per_arm():
    agent = rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL, noise_sigma=0.3), seed=0)
    agent.reset()
    obs = np.zeros((20, 33))
    actions = agent.act(obs) - agent.act(obs, explore=False)
    assert len(np.unique(actions.round(6), axis=0)) == 20  # the course code gave all arms the same


def test_agent_learns_on_schedule_after_warmup():
    agent = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(**{**SMALL, "learn_every": 4, "learn_times": 3, "warmup_steps": 8, "n_step": 1}), seed=0)
    obs = np.zeros((2, 33))
    for step in range(1, 25):
        agent.step(obs, agent.act(obs), np.zeros(2), obs, np.zeros(2))
        expected = 3 * len([s for s in range(9, step + 1) if s % 4 == 0])
        assert agent.updates == expected


def test_learn_returns_losses_and_moves_the_targets_by_tau():
    agent = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(**SMALL, tau=0.25, n_step=1), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        agent.step(rng.normal(size=(2, 33)), rng.uniform(-1, 1, (2, 4)), rng.random(2), rng.normal(size=(2, 33)),
                   np.zeros(2))
    target_before = [p.clone() for p in agent.critic_targets[0].parameters()]
    batch = agent.buffer.sample(16)
    with torch.no_grad():
        q_before = agent.critics[0](batch.obs, batch.actions).mean().item()
    losses = agent.learn(batch)
    assert set(losses) == {"critic_loss", "actor_loss", "mean_q"} and all(np.isfinite(list(losses.values())))
    assert losses["mean_q"] == pytest.approx(q_before)  # the critic's belief before this update
    for t, b, l in zip(agent.critic_targets[0].parameters(), target_before, agent.critics[0].parameters()):
        torch.testing.assert_close(t, 0.25 * l + 0.75 * b)


def test_learn_reports_mean_q_for_a_critic_loss_of_ones_own_too():
    # the library's critic_loss hands learn its Q of the batch; a learner's own asks the critic again
    class OwnLoss(rl.DDPGAgent):
        def critic_loss(self, batch):
            with torch.no_grad():
                target = batch.rewards + batch.discounts * self.critic_targets[0](
                    batch.next_obs, self.actor_target(batch.next_obs)).squeeze(1)
            return torch.nn.functional.mse_loss(self.critics[0](batch.obs, batch.actions).squeeze(1), target)

    rng = np.random.default_rng(0)
    for cls in (rl.DDPGAgent, OwnLoss):
        agent = cls(33, 4, 2, rl.DDPGConfig(**SMALL, n_step=1), seed=0)
        for _ in range(10):
            agent.step(rng.normal(size=(2, 33)), rng.uniform(-1, 1, (2, 4)), rng.random(2), rng.normal(size=(2, 33)),
                       np.zeros(2))
        batch = agent.buffer.sample(16)
        with torch.no_grad():
            q_before = agent.critics[0](batch.obs, batch.actions).mean().item()
        assert agent.learn(batch)["mean_q"] == pytest.approx(q_before)


def test_td_target_bootstraps_unless_terminated():
    agent = rl.DDPGAgent(3, 1, 1, rl.DDPGConfig(actor_hidden=(8,), critic_hidden=(8,), batch_size=2,
                                                gamma=0.9, n_step=1, lr_critic=1e-9, lr_actor=1e-9, grad_clip=None), seed=0)
    obs = torch.zeros(2, 3)
    batch = rl.Batch(obs, torch.zeros(2, 1), torch.tensor([1.0, 1.0]), obs + 1, torch.tensor([0.0, 1.0]),
                     torch.tensor([0.9, 0.9]))
    next_q = agent.critic_targets[0](batch.next_obs, agent.actor_target(batch.next_obs)).squeeze(1).detach()
    q = agent.critics[0](batch.obs, batch.actions).squeeze(1).detach()
    expected_target = torch.tensor([1.0 + 0.9 * next_q[0].item(), 1.0])
    loss = agent.learn(batch)["critic_loss"]
    assert loss == pytest.approx(((q - expected_target) ** 2).mean().item(), rel=1e-5)


def test_agent_is_reproducible_from_its_seed():
    def run(seed):
        agent = rl.DDPGAgent(33, 4, 3, rl.DDPGConfig(**SMALL), seed=seed)
        agent.reset()
        rng = np.random.default_rng(0)
        obs = rng.normal(size=(3, 33))
        for _ in range(30):
            actions = agent.act(obs)
            agent.step(obs, actions, rng.random(3), obs, np.zeros(3))
        return agent.act(obs)

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def test_noise_decays_per_episode_to_its_floor():
    agent = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(**SMALL, noise_sigma=0.4, noise_decay=0.5, noise_sigma_min=0.1))
    sigmas = []
    for _ in range(4):
        agent.reset()
        sigmas.append(agent.noise.sigma)
    assert sigmas == [0.4, 0.2, 0.1, 0.1]


def test_a_saved_agent_loads_acting_alike_with_its_config_episodes_and_seed(tmp_path):
    agent = rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL), seed=0)
    agent.reset()
    obs = np.ones((20, 33))
    path = tmp_path / "agent.pt"
    agent.save(path)
    loaded = rl.DDPGAgent.from_checkpoint(path)
    np.testing.assert_array_equal(loaded.act(obs, explore=False), agent.act(obs, explore=False))
    assert loaded.config == agent.config and loaded.episodes == 1
    # the copy's generators start from the seed the checkpoint records (a resumed run keeps its seed)
    assert loaded.seed == 0 and rl.DDPGAgent.from_checkpoint(path, seed=5).seed == 5
    with pytest.raises(ValueError, match="seed must be an integer or None"):
        rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL), seed=0.5)
    np.testing.assert_array_equal(loaded.noise.rng.standard_normal(8),
                                  rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL), seed=0).noise.rng.standard_normal(8))
    other = rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL), seed=9)
    other.load(path)
    np.testing.assert_array_equal(other.act(obs, explore=False), agent.act(obs, explore=False))


def test_loading_a_foreign_file_or_wrong_shapes_is_a_clear_error(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    agent = rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL))
    with pytest.raises(ValueError, match="not a reacher_lib checkpoint"):
        agent.load(junk)
    tensors = tmp_path / "tensors.pt"
    torch.save({"weights": torch.zeros(3)}, tensors)
    with pytest.raises(ValueError, match="not a reacher_lib"):
        agent.load(tensors)
    with pytest.raises(FileNotFoundError):
        agent.load(tmp_path / "missing.pt")
    path = tmp_path / "agent.pt"
    agent.save(path)
    with pytest.raises(ValueError, match="network shapes"):
        rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**{**SMALL, "actor_hidden": (16, 16)})).load(path)
    with pytest.raises(ValueError, match="num_arms"):
        rl.DDPGAgent(33, 4, 5, rl.DDPGConfig(**SMALL)).load(path)


def test_checkpoints_trained_on_earlier_arms_are_refused_in_one_line(tmp_path):
    agent = rl.DDPGAgent(33, 4, 20, rl.DDPGConfig(**SMALL))
    state = agent.state_dict()
    assert state["dynamics"] == rl.DYNAMICS_VERSION == 2
    for version in (1, None):  # the cap after the step (Reacher-v1); the first arm did not record it
        if version is None:
            del state["dynamics"]
        else:
            state["dynamics"] = version
        torch.save(state, tmp_path / "old.pt")
        expected = f"dynamics version {version or 0}; this reacher_lib simulates version 2"
        with pytest.raises(ValueError, match=expected) as caught:
            agent.load(tmp_path / "old.pt")
        assert "\n" not in str(caught.value)


def test_save_is_atomic_and_leaves_no_temporary_files(tmp_path):
    agent = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(**SMALL))
    path = tmp_path / "agent.pt"
    agent.save(path)
    agent.save(path)  # overwriting is fine
    assert [p.name for p in tmp_path.iterdir()] == ["agent.pt"]


def test_n_step_transitions_sum_discounted_rewards_and_stop_at_a_terminal_step():
    agent = rl.DDPGAgent(3, 1, 2, rl.DDPGConfig(actor_hidden=(4,), critic_hidden=(4,), batch_size=64,
                                                n_step=3, gamma=0.5, warmup_steps=10**6), seed=0)
    agent.reset()
    for t in range(5):
        obs = np.full((2, 3), float(t))
        done = np.array([False, t == 1])  # arm 1's episode ends at its second step
        agent.step(obs, np.zeros((2, 1)), np.array([1.0, 1.0]), obs + 1, done)
    buffer = agent.buffer
    assert len(buffer) == 2 * 3  # steps 0-2, 1-3 and 2-4
    np.testing.assert_allclose(buffer.rewards[:6:2], 1 + 0.5 + 0.25)
    np.testing.assert_array_equal(buffer.next_obs[:6:2, 0], [3.0, 4.0, 5.0])  # s_(t+3)
    # arm 1, window from step 0: rewards of steps 0 and 1, then its terminal step cuts it
    assert buffer.rewards[1] == pytest.approx(1.5) and buffer.terminated[1] == 1.0
    assert buffer.terminated[0] == 0.0
    agent.reset()  # a new episode starts a new window
    agent.step(np.zeros((2, 3)), np.zeros((2, 1)), np.ones(2), np.zeros((2, 3)), np.zeros(2))
    assert len(buffer) == 6
    np.testing.assert_allclose(buffer.discounts[:6], 0.5**3)  # each sample's own discount: gamma ** 3


def test_n_step_returns_alone_give_the_transition_begun_n_steps_ago():
    returns = rl.NStepReturns(n=2, gamma=0.9)
    assert returns.push(np.zeros((1, 3)), np.zeros((1, 1)), [1.0], np.ones((1, 3)), [False]) is None
    obs, actions, ret, next_obs, terminated, discount = returns.push(
        np.ones((1, 3)), np.ones((1, 1)), [2.0], np.full((1, 3), 2.0), [False])
    assert obs[0, 0] == 0.0 and next_obs[0, 0] == 2.0 and ret[0] == pytest.approx(1 + 0.9 * 2)
    assert not terminated[0] and discount.tolist() == pytest.approx([0.81])
    returns.reset()
    assert not returns.returns_next()  # the episode's first push gives nothing yet, its n-th does
    assert returns.push(np.zeros((1, 3)), np.zeros((1, 1)), [1.0], np.ones((1, 3)), [False]) is None
    assert returns.returns_next()
    with pytest.raises(ValueError, match="gamma must be in \\[0, 1\\]"):
        rl.NStepReturns(3, 1.5)


def test_learn_is_its_named_losses_in_sequence():
    """critic_loss and actor_loss are what learn steps on: the textbook formulas on a real batch."""
    agent = filled_agent()
    batch = agent.buffer.sample(16)
    with torch.no_grad():
        next_q = agent.critic_targets[0](batch.next_obs, agent.actor_target(batch.next_obs)).squeeze(1)
        y = batch.rewards + batch.discounts * (1 - batch.terminated) * next_q
        expected_critic = ((agent.critics[0](batch.obs, batch.actions).squeeze(1) - y) ** 2).mean()
        expected_actor = -agent.critics[0](batch.obs, agent.actor_local(batch.obs)).mean()
    critic_loss, actor_loss = agent.critic_loss(batch), agent.actor_loss(batch)
    torch.testing.assert_close(critic_loss, expected_critic)
    torch.testing.assert_close(actor_loss, expected_actor)
    assert critic_loss.requires_grad and actor_loss.requires_grad
    assert agent.learn(batch)["critic_loss"] == pytest.approx(critic_loss.item())


def test_action_l2_adds_the_mean_squared_action_to_the_actors_loss_and_zero_is_plain_ddpg():
    agent = filled_agent()
    batch = agent.buffer.sample(16)
    with torch.no_grad():
        actions = agent.actor_local(batch.obs)
        plain = -agent.critics[0](batch.obs, actions).mean()
    for weight in (0.0, 0.003, 0.5):
        agent.config = dataclasses.replace(agent.config, action_l2=weight)
        torch.testing.assert_close(agent.actor_loss(batch).detach(), plain + weight * (actions ** 2).mean())


def test_action_l2_pulls_saturated_actions_toward_zero_where_the_critic_has_no_opinion():
    agent = filled_agent()
    batch = agent.buffer.sample(32)
    with torch.no_grad():
        agent.actor_local.out.bias.fill_(2.0)  # tanh(2) = 0.96: every action near +1
        agent.critics[0].out.weight.zero_()    # Q(s, a) is a constant: it pulls the actions nowhere
    grads = {}
    for weight in (0.0, 1.0):
        agent.config = dataclasses.replace(agent.config, action_l2=weight)
        (grads[weight],) = torch.autograd.grad(agent.actor_loss(batch), agent.actor_local.out.bias)
    assert torch.all(grads[0.0] == 0)  # plain DDPG leaves such an actor where it is
    assert torch.all(grads[1.0] > 0)   # the penalty's descent lowers every action


def test_a_checkpoint_from_before_action_l2_loads_as_trained_without_it(tmp_path):
    agent = filled_agent()
    state = agent.state_dict()
    del state["config"]["action_l2"]
    torch.save(state, tmp_path / "old.pt")
    assert rl.DDPGAgent.from_checkpoint(tmp_path / "old.pt").config.action_l2 == 0.0


# -- TD3's options -----------------------------------------------------------------------------


def filled_agent(**config):
    """An agent whose buffer holds 40 transitions and which has not learned yet."""
    agent = rl.DDPGAgent(33, 4, 4, rl.DDPGConfig(**{**SMALL, "n_step": 1, "warmup_steps": 100, **config}), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        agent.step(rng.normal(size=(4, 33)), rng.uniform(-1, 1, (4, 4)), rng.random(4), rng.normal(size=(4, 33)),
                   np.zeros(4))
    return agent


def test_twin_critics_take_the_smaller_target():
    agent = filled_agent(twin_critics=True, gamma=0.9, lr_critic=1e-9, lr_actor=1e-9, grad_clip=None)
    batch = agent.buffer.sample(16)
    with torch.no_grad():
        next_actions = agent.actor_target(batch.next_obs)
        q1 = agent.critic_targets[0](batch.next_obs, next_actions).squeeze(1)
        q2 = agent.critic_targets[1](batch.next_obs, next_actions).squeeze(1)
        assert not torch.allclose(q1, q2)  # two differently initialised critics
        target = batch.rewards + 0.9 * torch.minimum(q1, q2)
        expected = sum(((critic(batch.obs, batch.actions).squeeze(1) - target) ** 2).mean()
                       for critic in (agent.critics[0], agent.critics[1]))
    assert agent.learn(batch)["critic_loss"] == pytest.approx(expected.item(), rel=1e-5)


def test_policy_delay_updates_the_actor_and_targets_every_nth_update():
    agent = filled_agent(policy_delay=3)
    actor_before = [p.clone() for p in agent.actor_local.parameters()]
    target_before = [p.clone() for p in agent.critic_targets[0].parameters()]
    for update in range(1, 4):
        critic_before = [p.clone() for p in agent.critics[0].parameters()]
        agent.learn(agent.buffer.sample(16))
        moved = lambda net, before: any(not torch.equal(p, b) for p, b in zip(net.parameters(), before))
        assert moved(agent.critics[0], critic_before)  # the critic learns every time
        assert moved(agent.actor_local, actor_before) == (update == 3)
        assert moved(agent.critic_targets[0], target_before) == (update == 3)


def test_target_smoothing_is_seeded_and_changes_the_update():
    def critic_after(**config):
        agent = filled_agent(**config)
        for _ in range(5):
            agent.learn(agent.buffer.sample(16))
        return torch.cat([p.flatten() for p in agent.critics[0].parameters()])

    smoothed = critic_after(target_noise=0.2)
    torch.testing.assert_close(smoothed, critic_after(target_noise=0.2), rtol=0, atol=0)
    assert not torch.equal(smoothed, critic_after())


def test_twin_critic_agent_round_trips_and_refuses_a_single_critic_checkpoint(tmp_path):
    agent = filled_agent(twin_critics=True)
    agent.learn(agent.buffer.sample(16))
    agent.save(tmp_path / "twin.pt")
    copy = rl.DDPGAgent.from_checkpoint(tmp_path / "twin.pt")
    for a, b in zip(agent.critic_targets[1].parameters(), copy.critic_targets[1].parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    filled_agent().save(tmp_path / "single.pt")
    with pytest.raises(ValueError, match="1 critic"):
        filled_agent(twin_critics=True).load(tmp_path / "single.pt")


def test_the_target_with_given_noise_is_the_critics_target_and_draws_nothing():
    agent = filled_agent(twin_critics=True, target_noise=0.2, target_noise_clip=0.3, gamma=0.9)
    batch = agent.buffer.sample(16)
    noise = torch.randn(16, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a = (agent.actor_target(batch.next_obs) + (0.2 * noise).clamp(-0.3, 0.3)).clamp(-1, 1)
        q = torch.minimum(*(target(batch.next_obs, a).squeeze(1) for target in agent.critic_targets))
    state = agent._smoothing_rng.get_state()
    y = agent.target_values(batch, noise)
    torch.testing.assert_close(y, batch.rewards + batch.discounts * q)  # no terminal transitions here
    assert torch.equal(agent._smoothing_rng.get_state(), state) and not y.requires_grad
    assert not torch.equal(agent.target_values(batch), agent.target_values(batch))  # its own draws, one each


def test_overestimation_reads_the_critic_where_exploring_stops_and_sums_the_greedy_actors_discounted_rewards(
        tmp_path):
    rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(actor_hidden=(16, 16), critic_hidden=(16, 16), warmup_steps=0), seed=0,
                 obs_scale=rl.OBSERVATION_SCALE).save(tmp_path / "agent.pt")

    def measured(horizon):  # the same agent, its generators from the seed it records, each time
        return rl.measure_overestimation(rl.DDPGAgent.from_checkpoint(tmp_path / "agent.pt"), episodes=2,
                                         horizon=horizon, seed=5)

    short, longer = measured(20), measured(40)
    assert list(short) == ["episode", "start", "arm", "q", "returns"]
    assert list(short["episode"]) == [0, 0, 1, 1] and list(short["arm"]) == [0, 1, 0, 1]
    assert ((0 <= short["start"]) & (short["start"] < rl.MAX_STEPS)).all()
    np.testing.assert_array_equal(short["q"], longer["q"])  # the same states, from the same seed
    assert (short["returns"] <= longer["returns"]).all()  # rewards are never negative: more steps add to it
    assert (longer["returns"] <= 0.04 * sum(0.99 ** k for k in range(40)) + 1e-9).all()


@pytest.mark.parametrize("field, value", [("policy_delay", 0), ("target_noise", -0.1), ("target_noise_clip", 0.0),
                                          ("twin_critics", "yes"), ("learn_slowdown", 0), ("learn_every_max", 0)])
def test_td3_options_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=f"DDPGConfig.{field}"):
        rl.DDPGConfig(**{field: value})


def test_learn_slowdown_halves_the_update_rate_every_n_episodes_down_to_its_floor(tmp_path):
    agent = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(**{**SMALL, "learn_slowdown": 2, "learn_every_max": 4}), seed=0)
    rates = []
    for _ in range(7):
        agent.reset()
        rates.append(agent.learning_interval)
    assert rates == [1, 1, 2, 2, 4, 4, 4]
    obs = np.zeros((2, 33))
    for _ in range(40):  # the buffer fills past a batch in 8 steps; then one update every 4 steps
        agent.step(obs, agent.act(obs), np.zeros(2), obs, np.zeros(2))
    assert agent.updates == len([s for s in range(1, 41) if s % 4 == 0 and 2 * (s - 2) >= 16])
    agent.save(tmp_path / "slow.pt")
    assert rl.DDPGAgent.from_checkpoint(tmp_path / "slow.pt").learning_interval == 4  # resumes at the same rate
    steady = rl.DDPGAgent(33, 4, 2, rl.DDPGConfig(**{**SMALL, "learn_slowdown": None}), seed=0)
    for _ in range(30):
        steady.reset()
    assert steady.learning_interval == 1  # None: the same rate throughout
