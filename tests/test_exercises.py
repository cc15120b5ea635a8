"""The exercise checkers: a right answer passes, and each typical wrong answer fails with its reason."""

import numpy as np
import pytest
import torch

import reacher_lib as rl


# -- replay buffer -----------------------------------------------------------------------------


class NoWrapBuffer(rl.ReplayBuffer):
    """Wrong: stops storing once full instead of overwriting the oldest."""

    def add(self, obs, actions, rewards, next_obs, terminated, discounts):
        room = self.capacity - len(self)
        if room > 0:
            super().add(obs[:room], actions[:room], rewards[:room], next_obs[:room], terminated[:room], discounts[:room])


class MixedRowsBuffer(rl.ReplayBuffer):
    """Wrong: draws a separate index for each field."""

    def sample(self, batch_size):
        batch = super().sample(batch_size)
        return batch._replace(rewards=batch.rewards[torch.randperm(batch_size)])


class UnseededBuffer(rl.ReplayBuffer):
    """Wrong: ignores the seed."""

    def __init__(self, capacity, obs_size, action_size, seed=None):
        super().__init__(capacity, obs_size, action_size, seed=None)


class OversamplingBuffer(rl.ReplayBuffer):
    """Wrong: samples past what it holds (picks up the zeros of empty slots)."""

    def sample(self, batch_size):
        index = self._rng.integers(0, self.capacity, batch_size)
        return rl.Batch(*(torch.from_numpy(a[index]) for a in
                          (self.obs, self.actions, self.rewards, self.next_obs, self.terminated, self.discounts)))


def test_replay_buffer_checker_passes_the_reference(capsys):
    rl.check_replay_buffer(rl.ReplayBuffer)
    assert "all 5 checks passed" in capsys.readouterr().out


@pytest.mark.parametrize("wrong, reason", [(NoWrapBuffer, "overwrite its oldest"),
                                           (MixedRowsBuffer, "different transitions"),
                                           (UnseededBuffer, "same seed"),
                                           (OversamplingBuffer, "should raise ValueError")])
def test_replay_buffer_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_replay_buffer(wrong)


# -- OU step -----------------------------------------------------------------------------------


def right_ou_step(state, mu, theta, sigma, rng):
    return state + theta * (mu - state) + sigma * rng.standard_normal(np.shape(state))


def test_ou_checker_passes_a_right_answer(capsys):
    rl.check_ou_step(right_ou_step)
    assert "all 3 checks passed" in capsys.readouterr().out


@pytest.mark.parametrize("wrong, reason", [
    (lambda x, mu, th, s, rng: x + th * (mu - x) + s * rng.random(np.shape(x)), "drifts"),  # the course bug
    (lambda x, mu, th, s, rng: x + th * (mu - x) + s * rng.standard_normal(), "move together"),
    (lambda x, mu, th, s, rng: x + th * (x - mu) + s * rng.standard_normal(np.shape(x)), "sigma = 0"),
    (lambda x, mu, th, s, rng: x - th * x + s * rng.standard_normal(np.shape(x)), "mu = 2"),
    (lambda x, mu, th, s, rng: x + th * (mu - x) + rng.standard_normal(np.shape(x)), "scaled by sigma"),
])
def test_ou_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_ou_step(wrong)


# -- TD target ---------------------------------------------------------------------------------


def test_td_target_checker_passes_a_right_answer(capsys):
    rl.check_td_target(lambda r, q, done, gamma: r + gamma * (1 - done) * q)
    assert "all 3 checks passed" in capsys.readouterr().out


@pytest.mark.parametrize("wrong, reason", [
    (lambda r, q, done, gamma: r + gamma * q, "must not bootstrap"),
    (lambda r, q, done, gamma: r + gamma * done * q, "wrong way"),
    (lambda r, q, done, gamma: r + (1 - done) * q, "discounted by gamma"),
    (lambda r, q, done, gamma: (r + gamma * (1 - done) * q)[:, None], "shape"),
])
def test_td_target_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_td_target(wrong)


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


def test_soft_update_checker_passes_a_right_answer_and_the_library(capsys):
    rl.check_soft_update(right_soft_update)
    rl.check_soft_update(rl.soft_update)
    assert capsys.readouterr().out.count("all 4 checks passed") == 2


@pytest.mark.parametrize("wrong, reason", [(swapped, "swapped"), (weights_swapped, "tau weighs"),
                                           (without_no_grad, "no_grad"), (new_tensors, "in place")])
def test_soft_update_checker_names_what_is_wrong(wrong, reason):
    with pytest.raises(AssertionError, match=reason):
        rl.check_soft_update(wrong)
