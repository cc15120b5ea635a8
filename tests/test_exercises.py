"""The exercise checkers: a right answer passes, and each typical wrong answer fails with its reason."""

import functools
import importlib.util
import pathlib
import re
import sys
import threading

import numpy as np
import pytest
import torch

import reacher_lib as rl
from reacher_lib import soft_update


# -- replay buffer -----------------------------------------------------------------------------


class ReferenceBuffer:
    """A right answer, written as a learner writes it (the library's own ReplayBuffer is refused)."""

    def __init__(self, capacity, obs_size, action_size, seed=None):
        self.capacity, self._next, self._size = capacity, 0, 0
        self.obs, self.next_obs = (np.zeros((capacity, obs_size), np.float32) for _ in range(2))
        self.actions = np.zeros((capacity, action_size), np.float32)
        self.rewards, self.terminated, self.discounts = (np.zeros(capacity, np.float32) for _ in range(3))
        self._rng = np.random.default_rng(seed)

    def __len__(self):
        return self._size

    def add(self, obs, actions, rewards, next_obs, terminated, discounts):
        rows = (self._next + np.arange(len(obs))) % self.capacity
        for name, values in zip(rl.Batch._fields, (obs, actions, rewards, next_obs, terminated, discounts)):
            getattr(self, name)[rows] = values
        self._next, self._size = (self._next + len(obs)) % self.capacity, min(self._size + len(obs), self.capacity)

    def sample(self, batch_size):
        if batch_size > len(self):
            raise ValueError(f"cannot sample {batch_size} from {len(self)}")
        rows = self._rng.integers(0, len(self), batch_size)
        return rl.Batch(*(torch.from_numpy(getattr(self, name)[rows]) for name in rl.Batch._fields))


class NoReplacementBuffer(ReferenceBuffer):
    """Wrong: draws without replacement."""

    def sample(self, batch_size):
        if batch_size > len(self):
            raise ValueError(f"cannot sample {batch_size} from {len(self)}")
        rows = self._rng.choice(len(self), batch_size, replace=False)
        return rl.Batch(*(torch.from_numpy(getattr(self, name)[rows]) for name in rl.Batch._fields))


class NoWrapBuffer(ReferenceBuffer):
    """Wrong: stops storing once full instead of overwriting the oldest."""

    def add(self, obs, actions, rewards, next_obs, terminated, discounts):
        room = self.capacity - len(self)
        if room > 0:
            super().add(obs[:room], actions[:room], rewards[:room], next_obs[:room], terminated[:room], discounts[:room])


class MixedRowsBuffer(ReferenceBuffer):
    """Wrong: draws a separate index for each field."""

    def sample(self, batch_size):
        batch = super().sample(batch_size)
        return batch._replace(rewards=batch.rewards[torch.randperm(batch_size)])


class UnseededBuffer(ReferenceBuffer):
    """Wrong: ignores the seed."""

    def __init__(self, capacity, obs_size, action_size, seed=None):
        super().__init__(capacity, obs_size, action_size, seed=None)


class OversamplingBuffer(ReferenceBuffer):
    """Wrong: samples past what it holds (picks up the zeros of empty slots)."""

    def sample(self, batch_size):
        index = self._rng.integers(0, self.capacity, batch_size)
        return rl.Batch(*(torch.from_numpy(a[index]) for a in
                          (self.obs, self.actions, self.rewards, self.next_obs, self.terminated, self.discounts)))


class NoRefusalBuffer(ReferenceBuffer):
    """Wrong: samples more than it holds without a word."""

    def sample(self, batch_size):
        index = self._rng.integers(0, len(self), batch_size)
        return rl.Batch(*(torch.from_numpy(getattr(self, name)[index]) for name in rl.Batch._fields))


class BlankBuffer(ReferenceBuffer):
    """A blank of `python reacher_lib.py exercises`."""

    def add(self, *transition):
        raise NotImplementedError("not written yet: write the arms' rows")


def test_replay_buffer_checker_passes_the_reference(capsys):
    rl.check_replay_buffer(ReferenceBuffer)
    assert "all 6 checks passed" in capsys.readouterr().out


@pytest.mark.parametrize("checker, own, write", [
    (rl.check_replay_buffer, rl.ReplayBuffer, "write the ring buffer yourself"),
    (rl.check_td_target, rl.td_target, "write the sum yourself"),
    (rl.check_soft_update, rl.soft_update, "write the formula yourself"),
    (rl.check_critic_loss, rl.DDPGAgent.critic_loss, "write the loss yourself"),
    (rl.check_actor_loss, rl.DDPGAgent.actor_loss, "write the loss yourself"),
    (rl.check_learn, rl.DDPGAgent.learn, "write the update yourself")])
def test_a_checker_refuses_the_library_s_own_answer_in_one_line(checker, own, write):
    with pytest.raises(rl.CheckFailed) as refused:
        checker(own)
    assert str(refused.value) == f"{checker.__name__}: that is `reacher_lib`'s own {own.__qualname__}; {write}"
    agent = rl.DDPGAgent(33, 4, 1, rl.DDPGConfig(buffer_size=100), seed=0)
    with pytest.raises(rl.CheckFailed, match="check_learn: that is `reacher_lib`'s own DDPGAgent.learn; write the"):
        rl.check_learn(agent.learn)  # bound to an agent, still the library's
    with pytest.raises(rl.CheckFailed, match="check_learn: that is `reacher_lib`'s own _actor_first; write the"):
        rl.check_learn(functools.partial(rl._actor_first))  # inside a partial, still the library's


class BuiltOnTheLibrary(rl.ReplayBuffer):
    pass


class WrapsTheLibrary(ReferenceBuffer):
    """Holds the library's buffer and hands it the work."""

    def __init__(self, capacity, obs_size, action_size, seed=None):
        super().__init__(capacity, obs_size, action_size, seed)
        self.inner = rl.ReplayBuffer(capacity, obs_size, action_size, seed)

    def add(self, *transition):
        self.inner.add(*transition)
        super().add(*transition)


# Names taken before the check: a refusal by module attribute would miss them, the watched calls do not.
_polyak, _pairs, _n_step_target, HeadStart = rl._polyak, rl._TensorPairs, rl._n_step_target, rl.HeadStart
captured_critic_loss, captured_actor_loss = rl.DDPGAgent.critic_loss, rl.DDPGAgent.actor_loss


def plain_update_with_the_library_s_soft_update(actor, critic, actor_target, critic_target, actor_optimizer,
                                                critic_optimizer, batch, tau, action_l2, grad_clip):
    losses = right_plain_update(actor, critic, actor_target, critic_target, actor_optimizer, critic_optimizer, batch,
                                0.0, action_l2, grad_clip)
    rl.soft_update(critic, critic_target, tau)
    rl.soft_update(actor, actor_target, tau)
    return losses


@pytest.mark.parametrize("checker, shortcut, called, write", [
    (rl.check_td_target, lambda r, q, d, g: rl.td_target(r, q, d, g), "td_target", "write the sum yourself"),
    (rl.check_td_target, lambda r, q, d, g: _n_step_target(r, d, q, g), "_n_step_target", "write the sum yourself"),
    (rl.check_soft_update, lambda local, target, tau: rl.soft_update(local, target, tau), "soft_update",
     "write the formula yourself"),
    (rl.check_soft_update, lambda local, target, tau: soft_update(local, target, tau), "soft_update",
     "write the formula yourself"),  # `from reacher_lib import soft_update`
    (rl.check_soft_update, lambda local, target, tau: _polyak(_pairs.of([(local, target)]), tau), "_polyak",
     "write the formula yourself"),
    (rl.check_critic_loss, lambda agent, batch: agent.critic_loss(batch), "DDPGAgent.critic_loss",
     "write the loss yourself"),
    (rl.check_critic_loss, lambda agent, batch: captured_critic_loss(agent, batch), "DDPGAgent.critic_loss",
     "write the loss yourself"),
    (rl.check_actor_loss, lambda agent, batch: captured_actor_loss(agent, batch), "DDPGAgent.actor_loss",
     "write the loss yourself"),
    (rl.check_learn, lambda agent, batch: agent.learn(batch), "DDPGAgent.learn", "write the update yourself"),
    # the agent's named steps, each refused as `learn` is
    (rl.check_learn, lambda agent, batch: {"critic_loss": agent.learn_critic(batch)[0],
                                           "actor_loss": agent.learn_actor(batch), "targets": agent.update_targets()},
     "DDPGAgent.learn_critic", "write the update yourself"),
    (rl.check_learn, lambda agent, batch: {"critic_loss": agent.step_critic(agent.critic_loss(batch)),
                                           "actor_loss": agent.learn_actor(batch)},
     "DDPGAgent.step_critic", "write the update yourself"),
    (rl.check_learn, lambda agent, batch: {"actor_loss": agent.learn_actor(batch)}, "DDPGAgent.learn_actor",
     "write the update yourself"),
    # the library's updates outside the agent: a classic mistake's, and the overlapped loop's head start
    (rl.check_learn, lambda agent, batch: rl._targets_left_behind(agent, batch) or {"critic_loss": 0.0,
                                                                                     "actor_loss": 0.0},
     "_targets_left_behind", "write the update yourself"),
    (rl.check_learn, lambda agent, batch: HeadStart(agent)._finish(rl._Ahead(0, batch=batch,
                                                                             loss=agent.critic_loss(batch))),
     "HeadStart.__init__", "write the update yourself"),
    (rl.check_ddpg_update, plain_update_with_the_library_s_soft_update, "soft_update", "write the update yourself"),
    (rl.check_replay_buffer, WrapsTheLibrary, "ReplayBuffer.__init__", "write the ring buffer yourself"),
    (rl.check_ou_step, lambda x, mu, theta, sigma, rng: rl.OUNoise.sample(
        type("Noise", (), dict(state=x, mu=mu, theta=theta, sigma=sigma, rng=rng))()), "OUNoise.sample",
     "write the step yourself"),
])
def test_a_checker_refuses_an_answer_that_calls_the_library_s_own_however_reached(checker, shortcut, called, write):
    with pytest.raises(rl.CheckFailed) as refused:
        checker(shortcut)
    assert str(refused.value) == f"{checker.__name__}: your answer calls `reacher_lib`'s own {called}; {write}"
    assert sys.gettrace() is None  # the watch is put back as it was
    with pytest.raises(rl.CheckFailed, match="BuiltOnTheLibrary builds on `reacher_lib`'s own ReplayBuffer; write"):
        rl.check_replay_buffer(BuiltOnTheLibrary)


def test_a_checker_refuses_the_library_copied_under_another_name(tmp_path, monkeypatch):
    copy = tmp_path / "mylib.py"
    copy.write_text("\n" + pathlib.Path(rl.__file__).read_text())  # every line one further down
    spec = importlib.util.spec_from_file_location("mylib", copy)
    mylib = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "mylib", mylib)
    spec.loader.exec_module(mylib)
    for checker, answer, said in [
        (rl.check_soft_update, mylib.soft_update, "that is a copy of `reacher_lib`'s own soft_update"),
        (rl.check_replay_buffer, mylib.ReplayBuffer, "ReplayBuffer builds on `reacher_lib`'s own ReplayBuffer."),
        (rl.check_soft_update, lambda local, target, tau: mylib.soft_update(local, target, tau),
         "your answer calls `reacher_lib`'s own soft_update"),
        (rl.check_td_target, lambda r, q, d, g: mylib._n_step_target(r, d, q, g),
         "your answer calls `reacher_lib`'s own _n_step_target"),
        (rl.check_critic_loss, lambda agent, batch: mylib.DDPGAgent.critic_loss(agent, batch),
         "your answer calls `reacher_lib`'s own DDPGAgent.critic_loss"),
        (rl.check_learn, lambda agent, batch: {"critic_loss": mylib.DDPGAgent.learn_critic(agent, batch)[0],
                                               "actor_loss": 0.0},
         "your answer calls `reacher_lib`'s own DDPGAgent.learn_critic"),
    ]:
        with pytest.raises(rl.CheckFailed, match=re.escape(said)):
            checker(answer)


def test_a_checker_refuses_an_answer_that_switches_off_its_watch():
    def unwatched(local, target, tau):
        sys.settrace(None)
        rl.soft_update(local, target, tau)

    with pytest.raises(rl.CheckFailed, match="check_soft_update: your answer switched off the checker's watch on its"
                                             " calls \\(sys.settrace\\); write the formula yourself"):
        rl.check_soft_update(unwatched)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the refusal ends the thread
def test_a_checker_watches_the_threads_an_answer_starts():
    def threaded(local, target, tau):
        worker = threading.Thread(target=rl.soft_update, args=(local, target, tau))
        worker.start()
        worker.join()

    with pytest.raises(rl.CheckFailed, match="your answer calls `reacher_lib`'s own soft_update"):
        rl.check_soft_update(threaded)
    assert threading.gettrace() is None  # put back afterwards


def test_the_library_s_own_losses_and_update_are_what_the_checkers_want():
    """The checkers refuse the library's own pieces, so this says that they would pass: on the
    checkers' agent and batch the library's losses and update equal the right answers'."""
    agent, batch = rl._loss_exercise_agent(action_l2=0.003)
    torch.testing.assert_close(rl.DDPGAgent.critic_loss(agent, batch), right_critic_loss(agent, batch))
    torch.testing.assert_close(rl.DDPGAgent.actor_loss(agent, batch), right_actor_loss(agent, batch))
    mine, theirs = rl._copy_with_gradients(agent), rl._copy_with_gradients(agent)
    learn_with()(mine, batch)
    theirs.learn(batch)
    assert rl._same_weights(rl._weights(mine), rl._weights(theirs))


@pytest.mark.parametrize("wrong, reason", [(NoWrapBuffer, "overwrite its oldest"),
                                           (MixedRowsBuffer, "different transitions"),
                                           (UnseededBuffer, "same seed"),
                                           (OversamplingBuffer, "sampled an empty row.*not from the whole capacity"),
                                           (NoRefusalBuffer, "should raise ValueError"),
                                           (NoReplacementBuffer, "without replacement"),
                                           (BlankBuffer, "not written yet: .*write the arms' rows")])
def test_replay_buffer_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_replay_buffer(wrong)


# -- OU step -----------------------------------------------------------------------------------


def right_ou_step(state, mu, theta, sigma, rng):
    return state + theta * (mu - state) + sigma * rng.standard_normal(np.shape(state))


def test_ou_checker_passes_a_right_answer(capsys):
    rl.check_ou_step(right_ou_step)
    rl.check_ou_step(lambda x, mu, th, s, rng: x + th * (mu - x) + rng.normal(0.0, s, np.shape(x)))  # the same draws
    assert capsys.readouterr().out.count("all 5 checks passed") == 2


def ignores_its_rng(state, mu, theta, sigma, rng):
    return state + theta * (mu - state) + sigma * np.random.standard_normal(np.shape(state))


def own_fixed_generator(state, mu, theta, sigma, rng):
    return state + theta * (mu - state) + sigma * np.random.default_rng(0).standard_normal(np.shape(state))


@pytest.mark.parametrize("wrong, reason", [
    (lambda x, mu, th, s, rng: x + th * (mu - x) + s * rng.random(np.shape(x)), "drifts"),  # the course bug
    (lambda x, mu, th, s, rng: x + th * (mu - x) + s * rng.standard_normal(), "move together"),
    (lambda x, mu, th, s, rng: x + th * (x - mu) + s * rng.standard_normal(np.shape(x)), "sigma = 0"),
    (lambda x, mu, th, s, rng: x - th * x + s * rng.standard_normal(np.shape(x)), "mu = 2"),
    (lambda x, mu, th, s, rng: x + th * (mu - x) + rng.standard_normal(np.shape(x)), "scaled by sigma"),
    (ignores_its_rng, "same seed gave different noise"),
    (own_fixed_generator, "gave the same noise"),
    (lambda x, mu, th, s, rng: x + th * (mu - x) + s * rng.standard_normal(x.shape[::-1]).T,
     "not the `rng`'s standard normal draws"),
])
def test_ou_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_ou_step(wrong)


# -- the n-step TD target -----------------------------------------------------------------------


def right_td_target(rewards, next_q, terminated, gamma):
    alive, y = torch.ones(len(next_q)), torch.zeros(len(next_q))
    for k in range(rewards.shape[1]):
        y = y + alive * gamma**k * rewards[:, k]
        alive = alive * (1 - terminated[:, k])
    return y + alive * gamma ** rewards.shape[1] * next_q


def vectorised_td_target(rewards, next_q, terminated, gamma):
    n = rewards.shape[1]
    alive_before = torch.cumprod(torch.cat([torch.ones(len(next_q), 1), 1 - terminated], dim=1), dim=1)
    discounts = torch.as_tensor(gamma).reshape(-1, 1) ** torch.arange(n + 1, dtype=torch.float32)  # (B or 1, n + 1)
    return (alive_before[:, :n] * discounts[:, :n] * rewards).sum(dim=1) + alive_before[:, n] * discounts[:, n] * next_q


def broadcasts_a_tensor_gamma(rewards, next_q, terminated, gamma):
    """Right for a number gamma; a (B,) gamma meets torch.arange(n) on the wrong axis."""
    n = rewards.shape[1]
    alive_before = torch.cumprod(torch.cat([torch.ones(len(next_q), 1), 1 - terminated], dim=1), dim=1)
    discounts = gamma ** torch.arange(n + 1, dtype=torch.float32)
    return (alive_before[:, :n] * discounts[:n] * rewards).sum(dim=1) + alive_before[:, n] * discounts[n] * next_q


def bootstraps_with_gamma(rewards, next_q, terminated, gamma):
    y = right_td_target(rewards, torch.zeros_like(next_q), terminated, gamma)
    return y + (1 - terminated).prod(dim=1) * gamma * next_q


def bootstraps_through_the_end(rewards, next_q, terminated, gamma):
    y = right_td_target(rewards, torch.zeros_like(next_q), terminated, gamma)
    return y + gamma ** rewards.shape[1] * next_q


def counts_rewards_after_the_end(rewards, next_q, terminated, gamma):
    n = rewards.shape[1]
    return (gamma ** torch.arange(n) * rewards).sum(dim=1) + (1 - terminated).prod(dim=1) * gamma**n * next_q


def undiscounted_rewards(rewards, next_q, terminated, gamma):
    y = right_td_target(rewards, next_q, terminated, 1.0)
    return y - (1 - terminated).prod(dim=1) * next_q + (1 - terminated).prod(dim=1) * gamma ** rewards.shape[1] * next_q


def drops_the_terminal_reward(rewards, next_q, terminated, gamma):
    alive_after = torch.cumprod(1 - terminated, dim=1)  # the classic slip: (1 - done) * (r + gamma q)
    y = (alive_after * gamma ** torch.arange(rewards.shape[1]) * rewards).sum(dim=1)
    return y + alive_after[:, -1] * gamma ** rewards.shape[1] * next_q


def test_td_target_checker_passes_right_answers(capsys):
    rl.check_td_target(right_td_target)
    rl.check_td_target(vectorised_td_target)
    assert capsys.readouterr().out.count("all 6 checks passed") == 2


@pytest.mark.parametrize("wrong, reason", [
    (bootstraps_with_gamma, "gamma \\*\\* n, not gamma"),
    (bootstraps_through_the_end, "must not bootstrap"),
    (counts_rewards_after_the_end, "belong to the next episode"),
    (undiscounted_rewards, "added undiscounted"),
    (drops_the_terminal_reward, "reward of the step that ends the episode still counts"),
    (lambda r, q, d, gamma: right_td_target(r, q, d, gamma)[:, None], "shape"),
    (lambda r, d, q, gamma: right_td_target(r, q, d, gamma), "td_target's order"),  # next_q and terminated swapped
    (broadcasts_a_tensor_gamma, "a \\(B,\\) gamma is one discount per row"),
    (lambda r, q, d, gamma: None, "return y as a torch tensor of shape \\(4,\\), got NoneType"),
    (lambda r, q, d, gamma: (_ for _ in ()).throw(NotImplementedError("not written yet: the target")), "not written yet"),
])
def test_td_target_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_td_target(wrong)


def test_td_target_checker_agrees_with_the_library_on_n_step_transitions():
    """The checker's answer and the agent's (NStepReturns, then td_target) are the same target."""
    returns = rl.NStepReturns(3, 0.9)
    rewards, done = [[1.0, 0.5], [2.0, 1.0], [0.5, 0.0]], [[False, False], [False, True], [False, False]]
    for r, d in zip(rewards, done):
        transition = returns.push(np.zeros((2, 1)), np.zeros((2, 1)), r, np.zeros((2, 1)), d)
    _, _, ret, _, terminated, discount = transition
    next_q = torch.tensor([3.0, -2.0])
    library = rl.td_target(torch.tensor(ret), next_q, torch.tensor(terminated, dtype=torch.float64), torch.tensor(discount))
    mine = right_td_target(torch.tensor(rewards).T, next_q, torch.tensor(done, dtype=torch.float32).T, 0.9)
    torch.testing.assert_close(library.float(), mine)


# -- TD3's target -----------------------------------------------------------------------------------


def td3_target_with(critics="critic_targets", actor="actor_target", pick=torch.minimum, scale=True, clip=True,
                    bounds=True, which=slice(None), gamma=False, done=True, detach=True, own_noise=False,
                    in_place=False, squeeze=True, smooth=True):
    """A learner's TD3 target, right unless told to make one classic mistake."""
    def y(agent, batch, noise):
        c = agent.config
        if own_noise:
            noise = torch.randn_like(noise)
        with torch.set_grad_enabled(not detach):
            smoothing = noise.mul_(c.target_noise) if in_place else noise * c.target_noise if scale else noise
            if clip:
                smoothing = smoothing.clamp(-c.target_noise_clip, c.target_noise_clip)
            a = getattr(agent, actor)(batch.next_obs) + (smoothing if smooth else 0)
            if bounds:
                a = a.clamp(-1, 1)
            values = [q(batch.next_obs, a) for q in getattr(agent, critics)[which]]
            next_q = functools.reduce(pick, values)
            next_q = next_q.squeeze(1) if squeeze else next_q
            discount = c.gamma if gamma else batch.discounts
            return batch.rewards + discount * (1 - batch.terminated if done else 1) * next_q
    return y


def test_td3_target_checker_passes_a_right_answer(capsys):
    rl.check_td3_target(td3_target_with())
    assert capsys.readouterr().out == "check_td3_target: the check passed\n"


@pytest.mark.parametrize("wrong, reason", [
    (td3_target_with(pick=torch.maximum), "the larger of the two target critics"),
    (td3_target_with(critics="critics"), "critics being trained"),
    (td3_target_with(actor="actor_local"), "actor being trained"),
    (td3_target_with(scale=False), "scale it by agent.config.target_noise"),
    (td3_target_with(clip=False), "the noise was not clipped"),
    (td3_target_with(bounds=False), "outside \\[-1, 1\\]"),
    (td3_target_with(which=slice(0, 1)), "one target critic's value for both"),
    (td3_target_with(which=slice(1, 2)), "one target critic's value for both"),
    (td3_target_with(gamma=True), "own discount"),
    (td3_target_with(done=False), "a terminal transition bootstrapped"),
    (td3_target_with(detach=False), "carries a gradient"),
    (td3_target_with(own_noise=True), "use the `noise` given"),
    (td3_target_with(in_place=True), "changed `noise` in place"),
    (td3_target_with(squeeze=False), "shape \\(B,\\)"),
    (td3_target_with(smooth=False), "no smoothing"),
])
def test_td3_target_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_td3_target(wrong)


def test_td3_target_checker_refuses_the_library_s_target():
    for shortcut, called in [(lambda agent, batch, noise: agent.target_values(batch, noise), "DDPGAgent.target_values"),
                             (lambda agent, batch, noise: rl.td_target(batch.rewards, batch.rewards, batch.terminated,
                                                                       batch.discounts), "td_target")]:
        with pytest.raises(rl.CheckFailed) as refused:
            rl.check_td3_target(shortcut)
        assert str(refused.value) == f"check_td3_target: your answer calls `reacher_lib`'s own {called};" \
                                     " write the target yourself"
    with pytest.raises(rl.CheckFailed, match="that is `reacher_lib`'s own DDPGAgent.target_values"):
        rl.check_td3_target(rl.DDPGAgent.target_values)


# -- the critic's and the actor's losses ----------------------------------------------------------


def right_critic_loss(agent, batch):
    with torch.no_grad():
        next_q = agent.critic_targets[0](batch.next_obs, agent.actor_target(batch.next_obs)).squeeze(1)
        y = batch.rewards + batch.discounts * (1 - batch.terminated) * next_q
    return ((agent.critics[0](batch.obs, batch.actions).squeeze(1) - y) ** 2).mean()


def critic_loss_with(target_critic="critic_targets", target_actor="actor_target", discount=None, detach=True,
                     done=lambda d: d, reduce="mean", step=False, squeeze=True, terminal_reward=True):
    def loss(agent, batch):
        critic_next = getattr(agent, target_critic)[0]
        actor_next = getattr(agent, target_actor)
        with torch.set_grad_enabled(not detach):
            next_q = critic_next(batch.next_obs, actor_next(batch.next_obs)).squeeze(1)
            d = batch.discounts if discount is None else discount(agent)
            y = batch.rewards + d * (1 - done(batch.terminated)) * next_q
            if not terminal_reward:
                y = (1 - batch.terminated) * (batch.rewards + d * next_q)
        q = agent.critics[0](batch.obs, batch.actions)
        error = ((q.squeeze(1) if squeeze else q) - y) ** 2
        value = error.mean() if reduce == "mean" else error.sum()
        if step:
            agent.critic_optimizer.zero_grad()
            value.backward(retain_graph=True)
            agent.critic_optimizer.step()
        return value
    return loss


def test_critic_loss_checker_passes_a_right_answer(capsys):
    rl.check_critic_loss(right_critic_loss)
    assert capsys.readouterr().out.count("all 2 checks passed") == 1


@pytest.mark.parametrize("wrong, reason", [
    (critic_loss_with(target_critic="critics", target_actor="actor_local"), "target networks"),
    (critic_loss_with(target_actor="actor_local"), "target actor"),
    (critic_loss_with(detach=False), "gradients into the target networks"),
    (critic_loss_with(done=lambda d: torch.zeros_like(d)), "a terminal transition bootstrapped"),
    (critic_loss_with(done=lambda d: 1 - d), "wrong way"),
    (critic_loss_with(discount=lambda agent: agent.config.gamma), "own discount.*not gamma"),
    (critic_loss_with(discount=lambda agent: agent.config.gamma ** agent.config.n_step), "gamma \\*\\* n_step"),
    (critic_loss_with(reduce="sum"), "mean, not sum"),
    (critic_loss_with(squeeze=False), "\\(B, 1\\) - \\(B,\\) broadcasts to \\(B, B\\)"),
    (critic_loss_with(terminal_reward=False), "reward of the step that ends the episode still counts"),
    (critic_loss_with(step=True), "changed the networks' weights"),
    (lambda agent, batch: right_critic_loss(agent, batch).item(), "scalar tensor"),
])
def test_critic_loss_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_critic_loss(wrong)


def right_actor_loss(agent, batch):
    actions = agent.actor_local(batch.obs)
    return -agent.critics[0](batch.obs, actions).mean() + agent.config.action_l2 * (actions ** 2).mean()


def plain_actor_loss(agent, batch):
    return -agent.critics[0](batch.obs, agent.actor_local(batch.obs)).mean()


def actor_loss_stepping_the_critic(agent, batch):
    loss = right_actor_loss(agent, batch)
    agent.critic_optimizer.zero_grad()
    loss.backward(retain_graph=True)
    agent.critic_optimizer.step()  # the classic mistake: the critic's optimiser stepped by the actor's loss
    return loss


def actor_loss_with_backward(agent, batch):
    loss = right_actor_loss(agent, batch)
    loss.backward(retain_graph=True)
    return loss


def test_actor_loss_checker_passes_a_right_answer(capsys):
    rl.check_actor_loss(right_actor_loss)
    assert capsys.readouterr().out.count("all 3 checks passed") == 1


@pytest.mark.parametrize("wrong, reason", [
    (lambda agent, batch: -right_actor_loss(agent, batch), "the sign"),
    (lambda agent, batch: -agent.critics[0](batch.obs, batch.actions).mean(), "judged by its own actions"),
    (lambda agent, batch: -agent.critic_targets[0](batch.obs, agent.actor_local(batch.obs)).mean(), "not its target"),
    (lambda agent, batch: -agent.critics[0](batch.obs, agent.actor_target(batch.obs)).mean(), "agent.actor_local"),
    (lambda agent, batch: -agent.critics[0](batch.obs, agent.actor_local(batch.obs)).sum(), "mean, not sum"),
    (plain_actor_loss, "action_l2 = 0.003: the loss lacks the\\s+penalty"),
    (lambda agent, batch: plain_actor_loss(agent, batch)
     + agent.config.action_l2 * (agent.actor_local(batch.obs) ** 2).sum(dim=1).mean(), "summed over each action's 4 entries"),
    (lambda agent, batch: 2 * right_actor_loss(agent, batch), "no classic mistake gives: check each term"),
    (lambda agent, batch: 2 * plain_actor_loss(agent, batch) - right_actor_loss(agent, batch), "pushes\\s+the actions toward"),
    (actor_loss_stepping_the_critic, "critic's weights changed"),
    (actor_loss_with_backward, "gradients into the critic"),
])
def test_actor_loss_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_actor_loss(wrong)


# -- the capstone ------------------------------------------------------------------------------


def capstone_critic_loss(agent, batch):
    """The capstone's critic loss: y from the learner's own TD target, a window of one summed return."""
    with torch.no_grad():
        next_q = agent.critic_targets[0](batch.next_obs, agent.actor_target(batch.next_obs)).squeeze(1)
        y = right_td_target(batch.rewards[:, None], next_q, batch.terminated[:, None], batch.discounts)
    return ((agent.critics[0](batch.obs, batch.actions).squeeze(1) - y) ** 2).mean()


class MyAgent(rl.DDPGAgent):
    def critic_loss(self, batch):
        return capstone_critic_loss(self, batch)

    def actor_loss(self, batch):
        return right_actor_loss(self, batch)

    def update_targets(self):
        for local, target in [(self.critics[0], self.critic_targets[0]), (self.actor_local, self.actor_target)]:
            right_soft_update(local, target, self.config.tau)


class MyUpdateAgent(MyAgent):
    def learn(self, batch):
        self.updates += 1
        return learn_with()(self, batch)


class InlineTargetAgent(MyUpdateAgent):
    def critic_loss(self, batch):  # right, but y written inline instead of with the learner's TD target
        return right_critic_loss(self, batch)


class MyNoise(rl.OUNoise):
    def sample(self):
        self.state = right_ou_step(self.state, self.mu, self.theta, self.sigma, self.rng)
        return self.state.copy()


def capstone(agent_class=None, buffer=NoWrapBuffer):
    """A short Reacher and an agent of the learner's pieces for it."""
    env = rl.ReacherEnv(num_arms=2, max_steps=30, seed=0)
    agent = (agent_class or MyUpdateAgent).for_env(env, rl.DDPGConfig(batch_size=8, warmup_steps=0), seed=0)
    agent.noise = MyNoise((2, 4), seed=0)
    if buffer is not None:
        agent.buffer = buffer(1000, 33, 4, seed=0)
    return env, agent


def run_episode_with(stored=lambda terminated, truncated: terminated, score=lambda sums: sums.mean(), steps=None):
    """A learner's episode loop, right by default."""
    def run_episode(env, agent):
        agent.reset()
        obs, _ = env.reset()
        sums = np.zeros(env.num_arms)
        for _ in range(env.max_steps if steps is None else steps):
            actions = agent.act(obs)
            next_obs, rewards, terminated, truncated, _ = env.step(actions)
            agent.step(obs, actions, rewards, next_obs, stored(terminated, truncated))
            obs, sums = next_obs, sums + rewards
        return score(sums)
    return run_episode


def run_episode_by_the_library(env, agent):
    return rl.train(env, agent, 1, progress=False, overlap=False).scores[-1]


@pytest.mark.parametrize("setup, run_episode, reason", [
    (lambda: capstone(buffer=None), run_episode_with(), "agent.buffer is a ReplayBuffer, the library's"),
    (lambda: capstone(buffer=BuiltOnTheLibrary), run_episode_with(), "BuiltOnTheLibrary, the library's or built on it"),
    (lambda: capstone(agent_class=MyAgent), run_episode_with(), "MyAgent.learn is still the library's"),
    (lambda: capstone(agent_class=InlineTargetAgent), run_episode_with(), "never called right_td_target"),
    (capstone, run_episode_with(stored=lambda terminated, truncated: terminated | truncated), "stored as terminal"),
    (capstone, run_episode_with(), "did not learn yet"),
    (capstone, run_episode_with(score=lambda sums: sums), "returned ndarray of shape \\(2,\\)"),
    (capstone, run_episode_with(score=lambda sums: sums.sum()), "the arms' rewards in it add up to"),
    (capstone, run_episode_with(score=lambda sums: 3.0), "returned 3.0000, but the arms' rewards"),
    (capstone, run_episode_with(steps=10), "episode 1 took 10 steps"),
    (capstone, run_episode_by_the_library, "your answer calls `reacher_lib`'s own train; write your own"),
])
def test_capstone_checker_names_what_is_wrong(setup, run_episode, reason):
    env, agent = setup()
    with pytest.raises(AssertionError, match=reason):
        rl.check_capstone(env, agent, run_episode, right_td_target, episodes=6)
    env.close()


def test_capstone_checker_refuses_the_library_s_loop_and_target():
    env, agent = capstone()
    with pytest.raises(rl.CheckFailed, match="check_capstone: that is `reacher_lib`'s own evaluate; write your own"):
        rl.check_capstone(env, agent, rl.evaluate, right_td_target)
    with pytest.raises(rl.CheckFailed, match="td_target is `reacher_lib`'s own td_target: pass yours"):
        rl.check_capstone(env, agent, run_episode_with(), rl.td_target)
    env.close()


# -- soft update -------------------------------------------------------------------------------


def right_soft_update(local, target, tau):
    with torch.no_grad():
        for t, l in zip(target.parameters(), local.parameters()):
            t.copy_(tau * l + (1 - tau) * t)


def swapped(local, target, tau):
    right_soft_update(target, local, tau)


def weights_swapped(local, target, tau):
    right_soft_update(local, target, 1 - tau)


def without_no_grad(local, target, tau):
    for t, l in zip(target.parameters(), local.parameters()):
        t.copy_(tau * l + (1 - tau) * t)


def new_tensors(local, target, tau):
    for name, l in local.named_parameters():
        module, attr = target, name
        *path, attr = name.split(".")
        for part in path:
            module = getattr(module, part)
        setattr(module, attr, torch.nn.Parameter((tau * l + (1 - tau) * getattr(module, attr)).detach()))


def rebound_data(local, target, tau):
    with torch.no_grad():
        for t, l in zip(target.parameters(), local.parameters()):
            t.data = tau * l + (1 - tau) * t  # a new tensor behind the same Parameter


def test_soft_update_checker_passes_a_right_answer(capsys):
    rl.check_soft_update(right_soft_update)
    assert capsys.readouterr().out.count("all 4 checks passed") == 1


@pytest.mark.parametrize("wrong, reason", [(swapped, "swapped"), (weights_swapped, "tau weighs"),
                                           (without_no_grad, "autograd"), (new_tensors, "in place"),
                                           (rebound_data, "in place")])
def test_soft_update_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_soft_update(wrong)


# -- the critic's forward pass ----------------------------------------------------------------


def right_critic_value(critic, obs, actions):
    features = torch.relu(critic.hidden[0](obs / critic.obs_scale))
    return critic.out(torch.relu(critic.hidden[1](torch.cat([features, actions], dim=1))))


def critic_value_with(scale=True, relu_first=True, join_first=False, relu_joined=False, last=lambda q: q):
    def value(critic, obs, actions):
        x = critic.hidden[0](obs / critic.obs_scale if scale else obs)
        x = torch.relu(x) if relu_first else x
        x = torch.cat([actions, x] if join_first else [x, actions], dim=1)
        return last(critic.out(torch.relu(critic.hidden[1](torch.relu(x) if relu_joined else x))))
    return value


def test_critic_forward_checker_passes_a_right_answer(capsys):
    rl.check_critic_forward(right_critic_value)
    assert capsys.readouterr().out == "check_critic_forward: all 2 checks passed\n"


@pytest.mark.parametrize("wrong, reason", [
    (critic_value_with(scale=False), "goes in raw"),
    (critic_value_with(relu_first=False, relu_joined=True), "the ReLU came after the action joined"),
    (critic_value_with(relu_joined=True), "cuts every negative action to 0"),
    (critic_value_with(relu_first=False), "pass a ReLU before the action joins"),
    (critic_value_with(join_first=True), "joined in front of the features"),
    (critic_value_with(last=torch.relu), "Q came out of a ReLU"),
    (critic_value_with(last=torch.tanh), "Q came out of a tanh"),
    (lambda critic, obs, actions: right_critic_value(critic, obs, actions).squeeze(1), "shape \\(16, 1\\)"),
    (lambda critic, obs, actions: critic.out(torch.relu(critic.hidden[1](critic.hidden[0](
        torch.cat([obs, actions], dim=1))))), "the first layer takes the observation alone"),
    (lambda critic, obs, actions: right_critic_value(critic, obs, actions).detach(), "carries no gradient"),
    (lambda critic, obs, actions: critic(obs, actions), "your answer calls `reacher_lib`'s own Critic.forward"),
])
def test_critic_forward_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_critic_forward(wrong)


# -- the learner's notebooks -------------------------------------------------------------------


def test_blank_solutions_keeps_the_code_around_and_says_what_to_write():
    source = ("def f(x):\n    # double x\n    ### BEGIN SOLUTION\n    return 2 * x\n    ### END SOLUTION\n\n\n"
              "rl.check(f)")
    blank = rl.blank_solutions(source)
    assert blank == ("def f(x):\n    # double x\n    raise NotImplementedError('not written yet: double x')\n\n\n"
                     "rl.check(f)")
    with pytest.raises(ValueError, match="no ### END SOLUTION"):
        rl.blank_solutions("### BEGIN SOLUTION\nx = 1")


def test_exercises_command_writes_the_notebooks_without_their_answers(tmp_path):
    import json
    import pathlib
    import subprocess
    import sys

    import nbclient
    import nbformat

    root = pathlib.Path(rl.__file__).parent
    done = subprocess.run([sys.executable, str(root / "reacher_lib.py"), "exercises", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    shipped_names = sorted(p.name for p in (root / "notebooks").glob("*.ipynb"))
    assert sorted(p.name for p in tmp_path.glob("*.ipynb")) == shipped_names  # the folder works on its own
    written = ["02_replay_buffer.ipynb", "03_exploration_noise.ipynb", "04_actor_and_critic.ipynb",
               "05_the_losses_and_the_update.ipynb", "09_your_own_ddpg.ipynb",
               "11_td3_against_an_optimistic_critic.ipynb"]
    assert [line.strip() for line in done.stdout.splitlines()[1:-1]] == written
    questions = ["06_training_and_the_solve_criterion.ipynb", "07_the_trained_agent.ipynb", "10_failure_modes.ipynb"]
    for name in sorted(set(shipped_names) - set(written)):
        shipped, copy = (json.loads((folder / name).read_text()) for folder in (root / "notebooks", tmp_path))
        outputs = [c.get("outputs") for c in copy["cells"] if c["cell_type"] == "code"]
        if name in questions:  # a written question, perhaps a prediction: no output shows the answer before it
            assert not any(outputs) and "Model answer" not in json.dumps(copy), name
        else:  # the reading notebooks keep their outputs to read
            assert outputs == [c.get("outputs") for c in shipped["cells"] if c["cell_type"] == "code"], name
        assert 'sys.path.insert(0, "..")' not in json.dumps(copy), name
    for name in written:
        shipped = json.loads((root / "notebooks" / name).read_text())
        learner = json.loads((tmp_path / name).read_text())
        blanks = 0
        for mine, theirs in zip(learner["cells"], shipped["cells"]):
            text, answer = "".join(mine["source"]), "".join(theirs["source"])
            assert mine["cell_type"] == "markdown" or ("### BEGIN SOLUTION" not in text and not mine.get("outputs"))
            blanks += text.count("raise NotImplementedError('not written yet") + text.count('raise NotImplementedError("not written yet')
            # the solutions put back give the shipped notebook, which the suite runs under nbval
            markdown = mine["cell_type"] == "markdown"
            assert rl.blank_solutions(answer, markdown).replace(
                'sys.path.insert(0, "..")  # reacher_lib.py lives one folder up', rl.LEARNER_IMPORT) == text
            assert "Model answer" not in text and "### BEGIN SOLUTION" not in text
        assert blanks >= 1, name
        # run from anywhere, every blank stops its exercise with "not written yet", and nothing else fails
        notebook = nbformat.read(tmp_path / name, as_version=4)
        nbclient.NotebookClient(notebook, timeout=600, allow_errors=True, kernel_name="python3",
                                resources={"metadata": {"path": str(tmp_path)}}).execute()
        errors = [o for c in notebook.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
        assert errors, name
        assert all("not written yet" in o["evalue"] for o in errors), (name, [o["evalue"] for o in errors])


def markdown_links(notebook_path):
    """The relative links and pictures in a notebook's markdown: (text of the cell, target)."""
    import json
    import re

    cells = json.loads(notebook_path.read_text())["cells"]
    for cell in cells:
        if cell["cell_type"] == "markdown":
            for target in re.findall(r"\]\(([^)\s]+)\)", "".join(cell["source"])):
                if not re.match(r"[a-z]+:", target) and not target.startswith("#"):
                    yield target.split("#")[0]


def test_every_link_between_notebooks_works_in_both_folders(tmp_path):
    """notebooks/ and the learner's exercises/ (from `write_exercises`): every relative link and
    picture in the notebooks' text opens a file that is there."""
    import pathlib

    shipped = pathlib.Path(rl.__file__).parent / "notebooks"
    rl.write_exercises(tmp_path)
    for folder in (shipped, tmp_path):
        links = [(path.name, target) for path in sorted(folder.glob("*.ipynb")) for target in markdown_links(path)]
        assert len(links) > 15, folder  # the "Next" links, the references, the pictures
        missing = [(name, target) for name, target in links if not (folder / target).exists()]
        assert not missing, (folder, missing)


# -- the whole update ---------------------------------------------------------------------------


def learn_with(zero_critic=True, zero_actor=True, clip=True, joint=False, actor_steps_critic=False, actor_first=False,
               targets_first=False, targets=True, returns=True):
    """A learner's `learn(agent, batch)`, right by default, with one classic slip switched on."""
    def learn(agent, batch):
        if targets_first:
            agent.update_targets()
        if joint:
            agent.critic_optimizer.zero_grad()
            agent.actor_optimizer.zero_grad()
            critic_loss, actor_loss = agent.critic_loss(batch), agent.actor_loss(batch)
            (critic_loss + actor_loss).backward()
            torch.nn.utils.clip_grad_norm_(agent.critics[0].parameters(), agent.config.grad_clip)
            agent.critic_optimizer.step()
            agent.actor_optimizer.step()
        else:
            losses = {}

            def critic_step():
                losses["critic"] = loss = agent.critic_loss(batch)
                if zero_critic:
                    agent.critic_optimizer.zero_grad()
                loss.backward()
                if clip:
                    torch.nn.utils.clip_grad_norm_(agent.critics[0].parameters(), agent.config.grad_clip)
                agent.critic_optimizer.step()

            def actor_step():
                losses["actor"] = loss = agent.actor_loss(batch)
                if zero_actor:
                    agent.actor_optimizer.zero_grad()
                loss.backward()
                agent.actor_optimizer.step()
                if actor_steps_critic:
                    agent.critic_optimizer.step()

            for step in (actor_step, critic_step) if actor_first else (critic_step, actor_step):
                step()
            critic_loss, actor_loss = losses["critic"], losses["actor"]
        if targets and not targets_first:
            agent.update_targets()
        if returns:
            return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item()}
    return learn


def learn_moving_the_actors_target_twice(agent, batch):
    losses = learn_with()(agent, batch)
    rl.soft_update(local=agent.actor_local, target=agent.actor_target, tau=agent.config.tau)
    return losses


def test_learn_checker_passes_a_right_answer(capsys):
    rl.check_learn(learn_with())
    assert capsys.readouterr().out.count("check_learn: the check passed") == 1


def right_plain_update(actor, critic, actor_target, critic_target, actor_optimizer, critic_optimizer, batch, tau,
                       action_l2, grad_clip):
    """Exercise 5's update, from the networks and optimisers alone."""
    obs, actions, rewards, next_obs, terminated, discounts = batch
    with torch.no_grad():
        y = rewards + discounts * (1 - terminated) * critic_target(next_obs, actor_target(next_obs)).squeeze(1)
    critic_loss = ((critic(obs, actions).squeeze(1) - y) ** 2).mean()
    critic_optimizer.zero_grad()
    critic_loss.backward()
    torch.nn.utils.clip_grad_norm_(critic.parameters(), grad_clip)
    critic_optimizer.step()
    mu = actor(obs)
    actor_loss = -critic(obs, mu).mean() + action_l2 * (mu ** 2).mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    with torch.no_grad():
        for net, target in ((critic, critic_target), (actor, actor_target)):
            for p, q in zip(net.parameters(), target.parameters()):
                q.lerp_(p, tau)
    return critic_loss.item(), actor_loss.item()


def test_plain_update_checker_passes_a_right_answer_and_names_what_is_wrong(capsys):
    rl.check_ddpg_update(right_plain_update)
    assert capsys.readouterr().out == "check_ddpg_update: the check passed\n"
    no_targets = lambda *args: right_plain_update(*args[:7], 0.0, *args[8:])  # noqa: E731
    with pytest.raises(AssertionError, match="the targets did not move"):
        rl.check_ddpg_update(no_targets)
    with pytest.raises(AssertionError, match="return the two losses as a pair of numbers"):
        rl.check_ddpg_update(lambda *args: {"critic_loss": right_plain_update(*args)[0]})


@pytest.mark.parametrize("wrong, reason", [
    (learn_with(zero_critic=False), "critic's optimiser was not zeroed"),
    (learn_with(zero_actor=False), "actor's optimiser was not zeroed"),
    (learn_with(joint=True), "actor's loss stepped the critic: one backward"),
    (learn_with(actor_steps_critic=True), "actor's loss stepped the critic: the actor's backward"),
    (learn_with(targets_first=True), "targets moved before the networks learned"),
    (learn_with(actor_first=True), "actor stepped before the critic"),
    (learn_with(clip=False), "not clipped"),
    (learn_with(targets=False), "targets did not move"),
    (learn_with(returns=False), "return the two losses"),
    (lambda agent, batch: {"critic_loss": 0.0, "actor_loss": 0.0}, "nothing changed"),
    (learn_moving_the_actors_target_twice, "the actor's target is not DDPG's update"),
    (lambda agent, batch: (_ for _ in ()).throw(NotImplementedError("not written yet: the update")), "not written yet"),
])
def test_learn_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_learn(wrong)


def nbgrader_cells():
    """(notebook, index, cell, its nbgrader metadata or None) for every cell of the shipped notebooks."""
    import json
    import pathlib

    for path in sorted((pathlib.Path(rl.NOTEBOOKS)).glob("*.ipynb")):
        for index, cell in enumerate(json.loads(path.read_text())["cells"]):
            yield path.name, index, cell, cell["metadata"].get("nbgrader")


def test_the_nbgrader_metadata_marks_every_solution_the_exercises_blank_and_every_checker_as_a_graded_test():
    """A teacher's `nbgrader generate_assignment` blanks what `exercises` blanks, and `nbgrader autograde`
    gives each checker's points: every cell with solution markers is an nbgrader solution cell (a code
    answer, or a written answer graded by hand), every checker call is a locked test cell with points,
    right after the answer it checks, and the grade ids are unique."""
    import re

    ids, previous = [], None
    for name, index, cell, grader in nbgrader_cells():
        source, where = "".join(cell["source"]), (name, index)
        marked = rl.SOLUTION_MARKERS[0] in (line.strip() for line in source.splitlines())  # whole marker lines
        assert marked == bool(grader and grader["solution"]), where
        assert marked or "BEGIN SOLUTION" not in source, where  # nbgrader would take any mention as a solution
        if grader:
            assert grader["schema_version"] == 3 and re.fullmatch(r"\d\d_\w+", grader["grade_id"]), where
            ids.append(grader["grade_id"])
        if marked and cell["cell_type"] == "markdown":  # a written question's answer, graded by hand
            assert grader["grade"] and grader["points"] > 0 and "Model answer" in source, where
        elif marked and grader["grade"]:  # a written answer in code (09's ideas), graded by hand
            assert grader["points"] > 0 and not grader["locked"] and "rl.check_" not in source, where
        elif marked:
            assert not grader["locked"] and "rl.check_" not in source, where
        if cell["cell_type"] == "code" and "rl.check_" in source:
            assert grader and grader["grade"] and grader["locked"] and grader["points"] > 0, where
            assert all(line.startswith(("rl.check_", "scores = rl.check_capstone(")) for line in source.splitlines()), where
            assert previous is not None and (previous[1]["solution"] or "check_capstone" in source), where
        if cell["cell_type"] == "code":
            previous = (where, grader or {"solution": False})
    assert len(ids) == len(set(ids)) and len(ids) >= 20


def test_every_blank_s_hint_is_a_line_of_prose_saying_what_to_write():
    import re

    for name, index, cell, _ in nbgrader_cells():
        if cell["cell_type"] != "code":
            continue
        for line in rl.blank_solutions("".join(cell["source"])).splitlines():
            hint = re.search(r"raise NotImplementedError\('not written yet: (.*)'\)", line)
            if hint:
                assert re.match(r"[a-z]", hint.group(1)) and not re.match(r"[\w.\[\]]+ = ", hint.group(1)), (name, index)
