"""The course's UnityEnvironment drop-in, and the Gymnasium interfaces."""

import os
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import reacher_lib as rl
from reacher_lib import UnityEnvironment


# -- the course's API --------------------------------------------------------------------------


def test_course_random_agent_loop_runs_unchanged(capsys):
    # As in the course's Continuous_Control notebook; only the import differs.
    env = UnityEnvironment(file_name="Reacher_Linux_NoVis/Reacher.x86_64")
    brain_name = env.brain_names[0]
    brain = env.brains[brain_name]
    env_info = env.reset(train_mode=True)[brain_name]
    num_agents = len(env_info.agents)
    action_size = brain.vector_action_space_size
    states = env_info.vector_observations
    state_size = states.shape[1]
    np.random.seed(0)
    scores = np.zeros(num_agents)
    steps = 0
    while True:
        actions = np.random.randn(num_agents, action_size)
        actions = np.clip(actions, -1, 1)
        env_info = env.step(actions)[brain_name]
        next_states = env_info.vector_observations
        rewards = env_info.rewards
        dones = env_info.local_done
        scores += env_info.rewards
        states = next_states
        steps += 1
        if np.any(dones):
            break
    env.close()

    assert (num_agents, state_size, action_size) == (20, 33, 4)
    assert brain.vector_observation_space_size == 33 and brain.vector_action_space_type == "continuous"
    assert steps == 1000 and all(dones) and all(env_info.max_reached)
    assert isinstance(rewards, list) and all(isinstance(r, float) for r in rewards)
    assert isinstance(dones, list) and all(isinstance(d, bool) for d in dones)
    assert states.shape == (20, 33)
    assert 0.0 <= np.mean(scores) < 1.5  # random play, as in the original (0.03 - 0.09 there)
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 1 and "ignored" in printed[0] and "Reacher.x86_64" in printed[0]


def test_course_ddpg_training_loop_runs_unchanged():
    # The shape of the course's ddpg() function, with reacher_lib's agent in it.
    env = UnityEnvironment(num_agents=20, max_steps=200, seed=3)
    brain_name = env.brain_names[0]
    brain = env.brains[brain_name]
    env_info = env.reset(train_mode=True)[brain_name]
    num_agents = len(env_info.agents)
    state_size, action_size = env_info.vector_observations.shape[1], brain.vector_action_space_size
    agent = rl.DDPGAgent(state_size, action_size, num_agents, rl.DDPGConfig(warmup_steps=50, batch_size=64),
                         seed=0, obs_scale=rl.OBSERVATION_SCALE)

    def ddpg(n_episodes=2, max_t=1000):
        scores = []
        for i_episode in range(1, n_episodes + 1):
            env_info = env.reset(train_mode=True)[brain_name]
            states = env_info.vector_observations
            agent.reset()
            score = np.zeros(num_agents)
            for t in range(max_t):
                actions = agent.act(states)
                env_info = env.step(actions)[brain_name]
                next_states = env_info.vector_observations
                rewards = env_info.rewards
                dones = env_info.local_done
                agent.step(states, actions, rewards, next_states, dones)
                states = next_states
                score += rewards
                if np.any(dones):
                    break
            scores.append(np.mean(score))
        return scores, t + 1

    scores, last_episode_steps = ddpg()
    env.close()
    assert len(scores) == 2 and last_episode_steps == 200
    assert agent.steps == 400 and agent.updates == 400 - 50
    # 20 transitions per step, less the 2 steps per episode that n-step returns hold back
    assert len(agent.buffer) == 20 * (400 - 2 * (agent.config.n_step - 1))


#: The first observation of the first arm, as the course's notebooks printed it from the original.
COURSE_FIRST_OBSERVATION = """[ 0.00000000e+00 -4.00000000e+00  0.00000000e+00  1.00000000e+00
 -0.00000000e+00 -0.00000000e+00 -4.37113883e-08  0.00000000e+00
  0.00000000e+00  0.00000000e+00  0.00000000e+00  0.00000000e+00
  0.00000000e+00  0.00000000e+00 -1.00000000e+01  0.00000000e+00
  1.00000000e+00 -0.00000000e+00 -0.00000000e+00 -4.37113883e-08
  0.00000000e+00  0.00000000e+00  0.00000000e+00  0.00000000e+00
  0.00000000e+00  0.00000000e+00"""


def _rotate(quaternion, v):
    """v turned by a quaternion x y z w, by the usual formula (as PhysX computes it)."""
    x, y, z, w = quaternion
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return R @ v


def test_the_first_observation_reads_as_every_course_notebook_printed_it():
    env = UnityEnvironment(seed=0)
    states = env.reset(train_mode=True)[env.brain_names[0]].vector_observations
    env.close()
    assert states.shape == (20, 33) and states.dtype == np.float64  # float32 values, as unityagents gave them
    printed = np.array2string(states[0], precision=8, separator=" ")
    assert printed.startswith(COURSE_FIRST_OBSERVATION)
    L = rl.OBSERVATION_LAYOUT
    np.testing.assert_array_equal(states[:, L["hand_position"]], [[0.0, 1.0, 0.0]] * 20)
    goal = states[:, L["goal_position"]]
    np.testing.assert_allclose(goal[:, 1], -1.0)  # y is up: the goal circles 1 below the shoulder
    np.testing.assert_allclose(np.hypot(goal[:, 0], goal[:, 2]), 8.0, rtol=1e-6)


def test_the_course_api_is_our_arm_written_in_unitys_axes():
    # The same physics: actions in the original's sense are ours negated, and every entry maps as
    # the README's axis table says. The hand entry is the original's constant.
    L = rl.OBSERVATION_LAYOUT
    env, ours = UnityEnvironment(seed=3), rl.ReacherEnv(20, seed=3)
    unity = env.reset()[env.brain_names[0]].vector_observations
    obs, _ = ours.reset()
    rng = np.random.default_rng(0)
    for _ in range(40):
        actions = rng.uniform(-1, 1, (20, 4))
        info = env.step(actions)[env.brain_names[0]]
        obs, reward, *_ = ours.step(-actions)
        np.testing.assert_array_equal(info.rewards, reward)
    unity = info.vector_observations
    for name, where in L.items():
        if name == "hand_position":
            continue
        mine = obs[:, where].astype(np.float64)
        if name.endswith("quaternion"):  # (x, y, z, w) -> (-x, -z, -y, w), sign kept from the rest value
            expected = -np.column_stack([-mine[:, 0], -mine[:, 2], -mine[:, 1], mine[:, 3]])
        elif name.endswith("angular_velocity"):
            expected = -mine[:, [0, 2, 1]]
        elif name == "goal_speed":
            expected = -mine
        else:  # positions and velocities
            expected = mine[:, [0, 2, 1]]
        np.testing.assert_allclose(unity[:, where], expected, atol=2e-5, err_msg=name)
    env.close(), ours.close()


def test_the_originals_numbers_agree_with_each_other_in_unitys_own_formulas():
    # In Unity's axes, as PhysX computes: a segment's centre sits along its turned local y, and
    # the upper segment's centre moves at w x r. Pins the quaternions' and the turns' signs.
    L = rl.OBSERVATION_LAYOUT
    with rl.ReacherEnv(20, seed=1, observation="original") as env:
        obs, _ = env.reset()
        rng = np.random.default_rng(1)
        for _ in range(60):
            obs = env.step(rng.uniform(-1, 1, (20, 4)))[0].astype(np.float64)
            for o in obs[:3]:
                upper_axis = _rotate(o[L["upper_quaternion"]], [0.0, 1.0, 0.0])
                np.testing.assert_allclose(o[L["upper_position"]], 4.0 * upper_axis, atol=1e-4)
                forearm = 7.0 * upper_axis + 3.0 * _rotate(o[L["forearm_quaternion"]], [0.0, 1.0, 0.0])
                np.testing.assert_allclose(o[L["forearm_position"]], forearm, atol=1e-4)
                np.testing.assert_allclose(o[L["upper_velocity"]],
                                           np.cross(o[L["upper_angular_velocity"]], o[L["upper_position"]]), atol=1e-3)


def test_quaternions_keep_their_sign_from_the_rest_value_as_physx_integrates_them():
    L = rl.OBSERVATION_LAYOUT
    with rl.ReacherEnv(20, seed=2, observation="original") as env:
        obs, _ = env.reset()
        rest = np.array([1.0, -0.0, -0.0, -4.371139e-08], dtype=np.float32)
        np.testing.assert_array_equal(obs[:, L["upper_quaternion"]], np.tile(rest, (20, 1)))
        turned = np.zeros(20)
        previous = obs
        for _ in range(300):  # full torque one way: the arms go round and round
            obs = env.step(np.tile([1.0, 0.3, 1.0, -0.3], (20, 1)))[0]
            for name in ("upper_quaternion", "forearm_quaternion"):
                assert ((obs[:, L[name]] * previous[:, L[name]]).sum(axis=1) > 0.9).all()  # no jump to -q
            turned += np.abs(np.sum(obs[:, L["upper_angular_velocity"]] ** 2, axis=1) ** 0.5) * 0.08
            previous = obs
        assert turned.min() > 4 * np.pi  # each arm turned through at least two full turns
        assert (obs[:, L["upper_quaternion"]][:, 3] > 0.1).any()  # ... so w changed sign on the way


def test_the_goal_turns_and_the_actions_push_in_the_originals_sense():
    L = rl.OBSERVATION_LAYOUT
    with rl.ReacherEnv(20, seed=4, observation="original") as env:
        obs, _ = env.reset()
        angle = lambda o: np.degrees(np.arctan2(o[:, L["goal_position"]][:, 0], o[:, L["goal_position"]][:, 2]))
        speed = obs[:, L["goal_speed"]][:, 0]
        # the original's goal sits at (8 sin a, -1, 8 cos a), a growing by the goal speed each physics step
        after = env.step(np.zeros((20, 4)))[0]
        np.testing.assert_allclose((angle(after) - angle(obs) + 180) % 360 - 180, 4 * speed, atol=1e-3)
        # AddTorque(x, 0, z) on a body turns it about +x and +z of Unity's axes
        for entry, (part, axis) in enumerate([("upper", 0), ("upper", 2), ("forearm", 0), ("forearm", 2)]):
            env.reset()
            push = np.zeros((20, 4))
            push[:, entry] = 1.0
            spin = env.step(push)[0][:, L[f"{part}_angular_velocity"]]
            assert (spin[:, axis] > 0.2).all() and (np.abs(spin[:, 1]) < 1e-6).all()


def test_course_api_takes_flat_and_list_actions_alike():
    results = []
    for shape in ("array", "flat", "list", "by brain"):
        env = UnityEnvironment(seed=1, max_steps=5)
        name = env.brain_names[0]
        env.reset()
        actions = np.linspace(-1, 1, 80).reshape(20, 4)
        given = {"array": actions, "flat": actions.ravel(), "list": actions.tolist(),
                 "by brain": {name: actions}}[shape]
        info = env.step(given)[name]
        results.append(info.vector_observations)
        np.testing.assert_array_equal(info.previous_vector_actions, actions.astype(np.float32))
        env.close()
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])


def test_course_api_rejects_bad_actions_and_settings_clearly():
    env = UnityEnvironment(max_steps=5)
    env.reset()
    with pytest.raises(ValueError, match=r"\(20, 4\) or \(80,\)"):
        env.step(np.zeros((20, 3)))
    with pytest.raises(ValueError, match=r"\(20, 4\) or \(80,\)"):
        env.step(np.zeros(79))
    with pytest.raises(ValueError, match="numbers"):
        env.step([["a"] * 4] * 20)
    with pytest.raises(ValueError, match="ReacherBrain"):
        env.step({"OtherBrain": np.zeros((20, 4))})
    with pytest.raises(ValueError, match="only 'goal_speed'"):
        env.reset(config={"goal_size": 5.0})
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full((20, 4), np.nan))
    env.close()
    env.close()  # twice is harmless
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()


def test_course_api_ends_every_arm_together_and_then_starts_over():
    env = UnityEnvironment(max_steps=3, seed=2)
    name = env.brain_names[0]
    first = env.reset(train_mode=True)[name]
    assert first.local_done == [False] * 20 and first.rewards == [0.0] * 20
    dones = [env.step(np.zeros((20, 4)))[name].local_done for _ in range(3)]
    assert dones[0] == dones[1] == [False] * 20 and dones[2] == [True] * 20
    after = env.step(np.zeros((20, 4)))[name]  # as Unity's agents did, a new episode begins
    assert after.local_done == [False] * 20
    env.close()


def test_course_api_goal_speed_reset_parameter():
    env = UnityEnvironment(max_steps=3)
    name = env.brain_names[0]
    still = env.reset(config={"goal_speed": 0.0})[name].vector_observations
    assert np.all(still[:, rl.OBSERVATION_LAYOUT["goal_speed"]] == 0.0)
    moving = env.reset()[name].vector_observations  # the setting stays, as in Unity
    assert np.all(moving[:, 32] == 0.0)
    env.close()


# -- Gymnasium ---------------------------------------------------------------------------------


def test_single_arm_env_is_registered_and_passes_the_checker_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the test
        env = gym.make(rl.GYMNASIUM_ID, render_mode="rgb_array")
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=4)
        assert obs.shape == (33,) and obs.dtype == np.float32
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float) and terminated is False and truncated is False
        assert env.render().shape == (480, 640, 3)
        env.close()


def test_single_arm_env_is_seeded_and_truncates_at_its_time_limit():
    env = gym.make(rl.GYMNASIUM_ID, max_steps=4)
    first, _ = env.reset(seed=11)
    again, _ = env.reset(seed=11)
    other, _ = env.reset(seed=12)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)  # a different goal
    env.reset(seed=0)
    ends = [env.step(np.zeros(4, dtype=np.float32))[2:4] for _ in range(4)]
    assert ends == [(False, False)] * 3 + [(False, True)]
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.reset()
        env.step(np.zeros(3))
    env.close()


def test_vector_env_has_batched_spaces_and_declares_its_autoreset_mode():
    envs = rl.ReacherVectorEnv(num_envs=20)
    assert isinstance(envs, gym.vector.VectorEnv) and envs.num_envs == 20
    assert envs.single_observation_space.shape == (33,) and envs.observation_space.shape == (20, 33)
    assert envs.single_action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    assert envs.action_space.shape == (20, 4)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    obs, info = envs.reset(seed=0)
    assert obs.shape == (20, 33) and envs.observation_space.contains(obs)
    envs.action_space.seed(0)
    obs, rewards, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert obs.shape == (20, 33) and rewards.shape == terminated.shape == truncated.shape == (20,)
    assert envs.observation_space.contains(obs)
    envs.close()


def test_vector_env_is_seeded():
    def run(seed):
        envs = rl.ReacherVectorEnv(num_envs=5, max_steps=10)
        rows = [envs.reset(seed=seed)[0]]
        for _ in range(3):
            rows.append(envs.step(np.full((5, 4), 0.3))[0])
        envs.close()
        return np.array(rows)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))
    with pytest.raises(ValueError, match="integer"):
        rl.ReacherVectorEnv(num_envs=2).reset(seed=[1, 2])


def test_vector_env_truncates_every_arm_together_then_autoresets_on_the_next_step():
    envs = gym.make_vec(rl.GYMNASIUM_ID, num_envs=3, vectorization_mode="vector_entry_point", max_steps=2)
    assert isinstance(envs.unwrapped, rl.ReacherVectorEnv)
    envs.reset(seed=1)
    envs.step(np.zeros((3, 4)))
    obs, rewards, terminated, truncated, _ = envs.step(np.zeros((3, 4)))
    assert truncated.all() and not terminated.any()
    obs, rewards, terminated, truncated, _ = envs.step(np.ones((3, 4)))  # ignored: the reset step
    assert not truncated.any() and np.all(rewards == 0)
    assert np.all(obs[:, 7:13] == 0) and np.all(obs[:, 20:26] == 0)  # a new episode: every arm at rest
    envs.close()


def test_the_course_style_ddpg_script_runs_against_the_course_api(capsys):
    # the learner-style agent the README's "How it differs" reports on: it must keep running here
    sys.path.insert(0, os.path.dirname(__file__))
    import course_style_ddpg

    scores = course_style_ddpg.ddpg(n_episodes=2, seed=0, max_t=40)
    assert len(scores) == 2 and all(0.0 <= s <= 40 * 0.04 for s in scores)
    assert capsys.readouterr().out.count("Episode") == 2
