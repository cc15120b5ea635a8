"""A DDPG agent written the way the course's learners wrote theirs, to check that the task learns
as the original did. It deliberately does not use reacher_lib's agent: it drives the environment
through the old `UnityEnvironment` API, with raw observations and the 20-arm settings of a
published course report (128-128 networks with leaky ReLU, learning rates 1e-3, tau 1e-3, batch
128, a buffer of 1e6, 10 updates every 20 steps, critic gradients clipped at 1, OU noise 0.15/0.2).

    python tests/course_style_ddpg.py --episodes 60 --seed 0

prints one line per episode: the 20-arm mean score.
"""

import argparse
import collections
import copy
import random

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from reacher_lib import UnityEnvironment

BUFFER_SIZE, BATCH_SIZE, GAMMA, TAU = int(1e6), 128, 0.99, 1e-3
LR_ACTOR, LR_CRITIC, LEARN_EVERY, LEARN_TIMES = 1e-3, 1e-3, 20, 10


def hidden_init(layer):
    lim = 1.0 / np.sqrt(layer.weight.data.size()[0])  # the course's choice (the output size)
    return (-lim, lim)


class Actor(nn.Module):
    def __init__(self, state_size, action_size, fc1=128, fc2=128):
        super().__init__()
        self.fc1, self.fc2, self.fc3 = nn.Linear(state_size, fc1), nn.Linear(fc1, fc2), nn.Linear(fc2, action_size)
        self.fc1.weight.data.uniform_(*hidden_init(self.fc1))
        self.fc2.weight.data.uniform_(*hidden_init(self.fc2))
        self.fc3.weight.data.uniform_(-3e-3, 3e-3)

    def forward(self, state):
        x = F.leaky_relu(self.fc1(state))
        return torch.tanh(self.fc3(F.leaky_relu(self.fc2(x))))


class Critic(nn.Module):
    def __init__(self, state_size, action_size, fcs1=128, fc2=128):
        super().__init__()
        self.fcs1, self.fc2, self.fc3 = nn.Linear(state_size, fcs1), nn.Linear(fcs1 + action_size, fc2), nn.Linear(fc2, 1)
        self.fcs1.weight.data.uniform_(*hidden_init(self.fcs1))
        self.fc2.weight.data.uniform_(*hidden_init(self.fc2))
        self.fc3.weight.data.uniform_(-3e-3, 3e-3)

    def forward(self, state, action):
        xs = F.leaky_relu(self.fcs1(state))
        return self.fc3(F.leaky_relu(self.fc2(torch.cat((xs, action), dim=1))))


class OUNoise:
    def __init__(self, size, mu=0.0, theta=0.15, sigma=0.2):
        self.mu, self.theta, self.sigma, self.size = mu * np.ones(size), theta, sigma, size
        self.reset()

    def reset(self):
        self.state = copy.copy(self.mu)

    def sample(self):
        dx = self.theta * (self.mu - self.state) + self.sigma * np.random.standard_normal(self.size)
        self.state = self.state + dx
        return self.state


class Agent:
    def __init__(self, state_size, action_size, num_agents):
        self.actor_local, self.actor_target = Actor(state_size, action_size), Actor(state_size, action_size)
        self.critic_local, self.critic_target = Critic(state_size, action_size), Critic(state_size, action_size)
        self.actor_optimizer = torch.optim.Adam(self.actor_local.parameters(), lr=LR_ACTOR)
        self.critic_optimizer = torch.optim.Adam(self.critic_local.parameters(), lr=LR_CRITIC)
        self.noise = OUNoise((num_agents, action_size))
        self.memory = collections.deque(maxlen=BUFFER_SIZE)
        self.t_step = 0

    def step(self, states, actions, rewards, next_states, dones):
        for experience in zip(states, actions, rewards, next_states, dones):
            self.memory.append(experience)
        self.t_step = (self.t_step + 1) % LEARN_EVERY
        if self.t_step == 0 and len(self.memory) > BATCH_SIZE:
            for _ in range(LEARN_TIMES):
                self.learn(random.sample(self.memory, k=BATCH_SIZE))

    def act(self, states, add_noise=True):
        states = torch.from_numpy(states).float()
        self.actor_local.eval()
        with torch.no_grad():
            actions = self.actor_local(states).numpy()
        self.actor_local.train()
        if add_noise:
            actions += self.noise.sample()
        return np.clip(actions, -1, 1)

    def reset(self):
        self.noise.reset()

    def learn(self, experiences):
        states, actions, rewards, next_states, dones = (
            torch.from_numpy(np.vstack(column)).float() for column in zip(*experiences))
        rewards, dones = rewards.view(-1, 1), dones.view(-1, 1)
        with torch.no_grad():
            q_targets = rewards + GAMMA * self.critic_target(next_states, self.actor_target(next_states)) * (1 - dones)
        critic_loss = F.mse_loss(self.critic_local(states, actions), q_targets)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critic_local.parameters(), 1)
        self.critic_optimizer.step()
        actor_loss = -self.critic_local(states, self.actor_local(states)).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        for local, target in ((self.critic_local, self.critic_target), (self.actor_local, self.actor_target)):
            for t, l in zip(target.parameters(), local.parameters()):
                t.data.copy_(TAU * l.data + (1.0 - TAU) * t.data)


def ddpg(n_episodes=60, seed=0, max_t=1000):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    env = UnityEnvironment(seed=seed)
    brain_name = env.brain_names[0]
    brain = env.brains[brain_name]
    env_info = env.reset(train_mode=True)[brain_name]
    num_agents = len(env_info.agents)
    agent = Agent(brain.vector_observation_space_size, brain.vector_action_space_size, num_agents)
    scores = []
    for i_episode in range(1, n_episodes + 1):
        env_info = env.reset(train_mode=True)[brain_name]
        states = env_info.vector_observations
        agent.reset()
        score = np.zeros(num_agents)
        for t in range(max_t):
            actions = agent.act(states)
            env_info = env.step(actions)[brain_name]
            next_states, rewards, dones = env_info.vector_observations, env_info.rewards, env_info.local_done
            agent.step(states, actions, rewards, next_states, dones)
            states = next_states
            score += rewards
            if np.any(dones):
                break
        scores.append(float(np.mean(score)))
        print(f"Episode {i_episode}\tScore: {scores[-1]:.2f}", flush=True)
    env.close()
    return scores


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    ddpg(args.episodes, args.seed)
