"""The solve criterion, the training loop, checkpoints, evaluation and pictures."""

import json
import os
import signal
import subprocess
import sys
import threading
import types

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

import reacher_lib as rl

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# -- the solve criterion -----------------------------------------------------------------------


def test_tracker_solves_at_the_episode_completing_the_first_winning_window():
    tracker = rl.ScoreTracker(threshold=30.0, window=3)
    for scores in ([12.0] * 20, [31.0] * 20, [33.0] * 20, [29.5] * 20, [36.0] * 20):
        tracker.add(scores)
    assert tracker.episode_scores == [12.0, 31.0, 33.0, 29.5, 36.0]
    assert tracker.window_means[2] == pytest.approx(25.3333, abs=1e-3)
    assert tracker.solved_at == 4  # episodes 2-4 average 31.17


def test_tracker_needs_a_full_window_and_counts_exactly_the_threshold():
    tracker = rl.ScoreTracker(threshold=30.0, window=100)
    for _ in range(99):
        tracker.add([40.0])
    assert tracker.solved_at is None  # 99 perfect episodes are not a window of 100
    tracker.add([40.0])
    assert tracker.solved_at == 100  # the earliest possible
    exact = rl.ScoreTracker(threshold=30.0, window=2)
    exact.add([30.0, 30.0])
    exact.add([29.0, 31.0])
    assert exact.solved_at == 2  # a mean of exactly 30 counts


def test_tracker_keeps_the_first_solve_and_uses_the_mean_over_arms():
    tracker = rl.ScoreTracker(threshold=10.0, window=2)
    for scores in ([0.0, 20.0], [10.0, 10.0], [0.0, 0.0], [20.0, 20.0]):
        tracker.add(scores)
    assert tracker.episode_scores == [10.0, 10.0, 0.0, 20.0]
    assert tracker.solved_at == 2  # and a later dip does not undo it


def test_tracker_rejects_bad_input():
    with pytest.raises(ValueError, match="window"):
        rl.ScoreTracker(window=0)
    tracker = rl.ScoreTracker()
    for bad in ([], [[1.0, 2.0]], [np.nan]):
        with pytest.raises(ValueError, match="arm_scores"):
            tracker.add(bad)
    assert tracker.episodes == 0


# -- training ----------------------------------------------------------------------------------

QUICK = dict(actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=16, buffer_size=5000, warmup_steps=10)


def quick_setup(seed=0, **config):
    env = rl.ReacherEnv(2, seed=seed, max_steps=50)
    agent = rl.DDPGAgent.for_env(env, rl.DDPGConfig(**{**QUICK, **config}), seed=seed)
    return env, agent


def test_train_records_every_episode_and_stops_when_solved():
    env, agent = quick_setup()
    history = rl.train(env, agent, max_episodes=10, threshold=-1.0, window=3, progress=False)
    assert history.solved_at == 3 and len(history.episode_scores) == 3  # solved, so it stopped
    assert history.arm_scores.shape == (3, 2)
    np.testing.assert_allclose(history.episode_scores, history.arm_scores.mean(axis=1))
    assert history.env_steps == 150 and history.updates > 0 and history.wall_seconds > 0
    env2, agent2 = quick_setup()
    longer = rl.train(env2, agent2, max_episodes=5, threshold=-1.0, window=3, stop_when_solved=False,
                      progress=False)
    assert len(longer.episode_scores) == 5 and longer.solved_at == 3


def test_train_keeps_each_episodes_critic_loss_and_mean_q(tmp_path):
    """Per episode, the means over its updates of the critic's loss and of Q(s, a) on the sampled
    batches, as the learner would log them; NaN where an episode had no update (the warm-up)."""
    env, agent = quick_setup(warmup_steps=60)  # the whole first episode (50 steps) is warm-up
    seen = []  # (episode, the update's numbers)
    learn = agent.learn
    agent.learn = lambda batch: seen.append((agent.episodes, learn(batch))) or seen[-1][1]
    history = rl.train(env, agent, max_episodes=3, window=100, progress=False, overlap=False)
    assert history.critic_losses.shape == history.mean_q.shape == (3,)
    assert np.isnan(history.critic_losses[0]) and np.isnan(history.mean_q[0])
    for episode in (2, 3):
        updates = [numbers for e, numbers in seen if e == episode]
        assert updates, "the later episodes learn"
        assert history.critic_losses[episode - 1] == pytest.approx(np.mean([u["critic_loss"] for u in updates]))
        assert history.mean_q[episode - 1] == pytest.approx(np.mean([u["mean_q"] for u in updates]))
    history.write_csv(tmp_path / "scores.csv")
    rows = [row.split(",") for row in (tmp_path / "scores.csv").read_text().splitlines()]
    loss, q = rows[0].index("critic_loss"), rows[0].index("mean_q")
    assert q == loss + 1 and rows[1][loss:q + 1] == ["nan", "nan"]
    assert float(rows[3][q]) == pytest.approx(history.mean_q[2], rel=1e-5)


@pytest.mark.parametrize("overlap", [False, True])
def test_train_times_each_part_of_each_episode_and_the_runs_two_sides(tmp_path, overlap):
    env, agent = quick_setup(seed=1, warmup_steps=50)  # the first episode is the warm-up
    history = rl.train(env, agent, max_episodes=3, window=100, progress=False, overlap=overlap)
    t = dict(zip(rl.TIMED_PARTS, history.timings.T))
    assert history.timings.shape == (3, len(rl.TIMED_PARTS)) and (history.timings >= 0).all()
    assert t["episode"].sum() <= history.wall_seconds
    assert (t["act"] + t["learn"] + t["store"] + t["send"] + t["wait"] <= t["episode"] * 1.001).all()
    assert t["learn"][0] == 0 < t["learn"][1]  # the warm-up learns nothing
    assert t["physics"].sum() == pytest.approx(history.physics_seconds)
    assert all((t[part].sum() > 0) == overlap for part in ("send", "wait", "worker_idle"))
    summary = history.summary()
    assert summary["main_busy_seconds"] == pytest.approx(history.wall_seconds - t["wait"].sum(), abs=0.06)
    # the physics' side: the worker's time less its waiting, or this process's physics (to 0.1 s)
    physics = history.wall_seconds - t["worker_idle"].sum() if overlap else t["physics"].sum()
    assert 0 < physics and summary["physics_busy_seconds"] == pytest.approx(physics, abs=0.051)
    assert summary["physics_busy_seconds"] <= summary["main_busy_seconds"] + summary["wait_seconds"] + 0.06
    history.write_csv(tmp_path / "scores.csv")
    header = (tmp_path / "scores.csv").read_text().splitlines()[0].split(",")
    assert header[-len(rl.TIMED_PARTS):] == [f"{part}_seconds" for part in rl.TIMED_PARTS]


def test_train_is_reproducible_from_the_seeds():
    runs = []
    for _ in range(2):
        env, agent = quick_setup(seed=3)
        runs.append(rl.train(env, agent, max_episodes=3, window=100, progress=False).arm_scores)
    np.testing.assert_array_equal(runs[0], runs[1])


def test_both_loops_make_the_same_run_from_the_same_seeds(monkeypatch):
    ahead = []  # the critic's parts each update did before its own step (0: its minibatch waited for it)
    begun = rl.HeadStart._begun

    def counting(self, pending, step):
        if pending is not None and pending.step == step and (pending.batch is not None or pending.index is not None):
            ahead.append(0 if pending.batch is None else 1 + pending.stepped)
        return begun(self, pending, step)

    monkeypatch.setattr(rl.HeadStart, "_begun", counting)

    def run(overlap, **config):
        env, agent = quick_setup(seed=4, **config)
        history = rl.train(env, agent, max_episodes=3, window=100, progress=False, overlap=overlap)
        weights = torch.cat([p.detach().flatten() for p in agent.critics.parameters()])
        next_goals = env.reset()[0][:, rl.OBSERVATION_LAYOUT["goal_speed"]]
        return history.arm_scores, weights, agent.updates, next_goals

    # the overlapped loop learns while the worker steps, yet every update and draw is the plain loop's,
    # with minibatches that hold the step under way (a buffer of 120, full and wrapping, two updates a
    # step) or seldom do (one of 5,000); with the critics' parts done in the steps before an update
    # where they learn nothing (learning every 2, 4 and 8 steps as the episodes go, or every 3 from
    # a wrapping buffer, where some minibatches wait for their transitions); and the environment's
    # generator goes on from the worker's
    for config in ({}, {"buffer_size": 120, "learn_times": 2, "warmup_steps": 20},
                   {"learn_every": 2, "learn_slowdown": 1, "learn_every_max": 8},
                   {"buffer_size": 120, "learn_every": 3, "warmup_steps": 20}):
        ahead.clear()
        overlapped = run(True, **config)
        parts = set(ahead)
        sequential = run(False, **config)
        np.testing.assert_array_equal(overlapped[0], sequential[0])
        assert torch.equal(overlapped[1], sequential[1]) and overlapped[2] == sequential[2] > 0
        np.testing.assert_array_equal(overlapped[3], sequential[3])
        if "learn_every" in config:  # the updates spread over the steps before theirs, and some could not be
            assert parts == {0, 1, 2} if config["learn_every"] == 3 else {1, 2} <= parts, (config, parts)
    assert not np.array_equal(run(True)[0], run(True, lr_actor=1e-2)[0])  # scores that tell runs apart


def _made_here(recorded: dict) -> str | None:
    """Why this machine may not repeat a run that `recorded` (its summary's machine) made, or None."""
    here = rl.machine()
    if os.environ.get("OPENBLAS_CORETYPE"):
        return f"OPENBLAS_CORETYPE={os.environ['OPENBLAS_CORETYPE']} picks other kernels than the run's"
    if not here["cpu"].startswith(recorded["cpu"]) or any(here[k] != v for k, v in recorded.items() if k != "cpu"):
        return f"the run was made on {recorded}, this is {here}: other kernels, other last digits"
    return None


@pytest.mark.parametrize("run", ["default_runs/seed0", "default_runs/overlapped_seed0", "td3_runs/td3"])
def test_a_committed_run_comes_out_again_to_the_last_digit(run, tmp_path):
    """The first two episodes of a recorded run, made again by `train` from its summary: every
    column of scores.csv but the times is the one committed, in both loops and with TD3's changes."""
    folder = os.path.join(ROOT, "notebooks", run)
    with open(os.path.join(folder, "summary.json")) as f:
        summary = json.load(f)
    if (why := _made_here(summary["machine"])) is not None:
        pytest.skip(why)
    with rl.ReacherEnv(summary["num_arms"], seed=summary["seed"]) as env:
        agent = rl.DDPGAgent.for_env(env, rl.DDPGConfig(**summary["config"]), seed=summary["seed"])
        history = rl.train(env, agent, 2, progress=False, overlap=summary["overlap"],
                           torch_threads=summary["torch_threads"])
    history.write_csv(tmp_path / "scores.csv")

    def without_times(path, rows):
        with open(path) as f:
            lines = [line.strip().split(",") for line in f][:rows + 1]
        keep = [i for i, name in enumerate(lines[0]) if not name.endswith("_seconds")]
        return [[line[i] for i in keep] for line in lines]

    assert without_times(tmp_path / "scores.csv", 2) == without_times(os.path.join(folder, "scores.csv"), 2)
    assert history.updates > 0  # the second episode learned


def test_an_update_begun_ahead_is_never_left_across_an_episodes_end():
    def steps_until_the_critic_steps_ahead(steps_left):
        """Make the overlapped loop's calls in one process; return the head start and the step (1-49)
        at which a step that learns nothing stepped the critic of the coming update, or None."""
        env, agent = quick_setup(seed=5, learn_every=4, learn_slowdown=None)  # 50 steps an episode
        head_start = rl.HeadStart.for_agent(agent)
        obs, _ = env.reset()
        head_start.reset()
        for step in range(1, 50):
            updates = agent.updates
            head_start.learn_ahead(steps_left(step))
            if agent.updates > updates and step % 4:
                return head_start, step
            actions = agent.act(obs)
            next_obs, rewards, terminated, truncated, _ = env.step(actions)
            head_start.step(obs, actions, rewards, next_obs, terminated)
            obs = next_obs
        return head_start, None

    head_start, step = steps_until_the_critic_steps_ahead(lambda step: 3)  # told, wrongly, that 3 steps are left
    assert step is not None
    with pytest.raises(RuntimeError, match="learn_ahead"):  # never an update half done in the next episode
        head_start.reset()
    head_start, step = steps_until_the_critic_steps_ahead(lambda step: 0)  # each step the last: nothing starts early
    assert step is None
    head_start.reset()


def test_the_head_start_serves_only_an_agent_whose_step_and_buffer_are_the_library_s():
    env, agent = quick_setup()
    assert rl.HeadStart.for_agent(agent).agent is agent
    agent.buffer = type("OwnBuffer", (), {})()  # a learner's own: the agent's step does all the learning
    assert rl.HeadStart.for_agent(agent) is None

    class Stepping(rl.DDPGAgent):
        def step(self, *transition):
            return super().step(*transition)

    assert rl.HeadStart.for_agent(Stepping.for_env(env, agent.config)) is None
    assert rl.HeadStart.for_agent(object()) is None


def _children() -> set[int]:
    """Live child processes of this one (Linux's /proc), to check that no worker outlives its run."""
    import os

    found = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == os.getpid() and fields[0] != "Z":
                found.add(int(entry))
    return found


@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self"), reason="reads the process table from /proc")
def test_the_worker_ends_with_the_run_on_ctrl_c_and_on_errors(tmp_path, monkeypatch):
    before = _children()
    env, agent = quick_setup()
    real_store, calls = agent.store, []  # both loops store through it

    def store(*transition):
        calls.append(1)
        assert len(_children() - before) == 1  # the worker steps the arms meanwhile
        if len(calls) == 70:  # in the second episode
            raise KeyboardInterrupt
        return real_store(*transition)

    monkeypatch.setattr(agent, "store", store)
    history = rl.train(env, agent, max_episodes=10, window=100, checkpoint=tmp_path / "run.pt", progress=False)
    assert history.interrupted and len(history.episode_scores) == 1 and agent.episodes == 1
    assert _children() == before
    monkeypatch.setattr(agent, "store", lambda *transition: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        rl.train(env, agent, max_episodes=2, progress=False)
    assert _children() == before


def test_a_dead_worker_is_a_clear_error_not_a_hang():
    env, _ = quick_setup()
    worker = rl.EnvWorker(env)
    worker.reset(seed=0)
    worker.process.kill()
    worker.process.wait()
    with pytest.raises(RuntimeError, match="physics worker process .* died"):
        worker.step_async(np.zeros((2, 4)))
        worker.step_wait()
    worker.close()
    with pytest.raises(RuntimeError, match="closed"):
        worker.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 4\)"):  # its errors are the env's
        with rl.EnvWorker(env) as fresh:
            fresh.reset()
            fresh.step_async(np.zeros(3))
            fresh.step_wait()


def test_an_episode_left_unfinished_does_not_confuse_the_workers_next_reply():
    env, _ = quick_setup()
    with rl.EnvWorker(env) as worker:
        steps = worker.rollout(lambda obs: np.full((2, 4), 0.5), seed=5)
        next(steps), next(steps)  # the third step is under way when the episode is dropped
        obs = worker.reset(seed=5)
    np.testing.assert_array_equal(obs, env.reset(seed=5)[0])


def test_checkpoint_and_resume_continue_the_run(tmp_path):
    path = tmp_path / "run.pt"
    env, agent = quick_setup()
    first = rl.train(env, agent, max_episodes=2, window=100, checkpoint=path, progress=False)
    env2, agent2 = quick_setup(seed=9)
    resumed = rl.train(env2, agent2, max_episodes=4, window=100, checkpoint=path, resume=True, progress=False)
    assert len(resumed.episode_scores) == 4
    np.testing.assert_array_equal(resumed.arm_scores[:2], first.arm_scores)
    assert agent2.episodes == 4 and agent2.updates > agent.updates
    assert resumed.env_steps == 200
    np.testing.assert_array_equal(resumed.critic_losses[:2], first.critic_losses)  # the diagnostics carry over too
    assert len(resumed.mean_q) == 4
    loaded = rl.DDPGAgent.from_checkpoint(path)  # a training checkpoint also loads as an agent
    assert loaded.episodes == 4


def test_ctrl_c_stops_cleanly_saves_and_returns_what_there_is(tmp_path, monkeypatch):
    path = tmp_path / "run.pt"
    env, agent = quick_setup()
    real_step, calls = env.step, []

    def step(actions):
        calls.append(1)
        if len(calls) == 120:  # in the third episode
            raise KeyboardInterrupt
        return real_step(actions)

    monkeypatch.setattr(env, "step", step)
    history = rl.train(env, agent, max_episodes=10, window=100, checkpoint=path, progress=False, overlap=False)
    assert history.interrupted and len(history.episode_scores) == 2
    assert agent.episodes == 2  # the unfinished third episode does not count
    state = torch.load(path, weights_only=True)
    assert state["training"]["arm_scores"].shape == (2, 2)


def test_a_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "run.pt"
    env, agent = quick_setup()
    rl.train(env, agent, max_episodes=1, window=100, checkpoint=path, progress=False)
    good = path.read_bytes()
    monkeypatch.setattr(agent, "learn", lambda batch: {"critic_loss": float("nan"), "actor_loss": 0.0})
    with pytest.raises(RuntimeError, match="nan.*last good checkpoint"):
        rl.train(env, agent, max_episodes=3, window=100, checkpoint=path, resume=True, progress=False)
    assert path.read_bytes() == good


def test_train_rejects_a_mismatched_agent_and_bad_arguments(tmp_path):
    env, _ = quick_setup()
    other = rl.DDPGAgent(33, 4, 5, rl.DDPGConfig(**QUICK))
    with pytest.raises(ValueError, match="arms"):
        rl.train(env, other, max_episodes=1, progress=False)
    _, agent = quick_setup()
    with pytest.raises(ValueError, match="max_episodes"):
        rl.train(env, agent, max_episodes=0)
    with pytest.raises(ValueError, match="resume"):
        rl.train(env, agent, max_episodes=1, resume=True)
    with pytest.raises(ValueError, match="overlap"):
        rl.train(env, agent, max_episodes=1, overlap="yes")
    with pytest.raises(ValueError, match="overlap=False"):  # a window cannot show another process's arms
        rl.EnvWorker(types.SimpleNamespace(render_mode="human"))
    agent_only = tmp_path / "agent.pt"
    agent.save(agent_only)
    with pytest.raises(ValueError, match="not a training run"):
        rl.train(env, agent, max_episodes=1, checkpoint=agent_only, resume=True, progress=False)


# -- evaluation and pictures -------------------------------------------------------------------


def test_evaluate_runs_without_noise_and_repeats_under_a_seed():
    env, agent = quick_setup()
    agent.reset()
    policy = rl.greedy_policy(agent)
    first = rl.evaluate(env, policy, episodes=2, seed=5)
    again = rl.evaluate(env, policy, episodes=2, seed=5)
    assert first.shape == (2, 2)
    np.testing.assert_array_equal(first, again)


def test_plot_scores_draws_scores_window_and_threshold():
    import matplotlib
    matplotlib.use("Agg")
    tracker = rl.ScoreTracker(window=3)
    for score in (10.0, 31.0, 35.0, 36.0):
        tracker.add([score])
    ax = rl.plot_scores(tracker)
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert "episode score (mean over arms)" in lines and "solved at episode 4" in lines
    # the window's mean from the episode that fills the window; before it, labelled as the mean so far
    window, so_far = lines["mean of the last 3 episodes"], lines["mean so far (fewer than 3 episodes)"]
    np.testing.assert_allclose(window.get_xdata(), [3, 4])
    np.testing.assert_allclose(window.get_ydata(), [76 / 3, 34.0])
    np.testing.assert_allclose(so_far.get_xdata(), [1, 2, 3])
    np.testing.assert_allclose(so_far.get_ydata(), [10.0, 20.5, 76 / 3])
    short = rl.ScoreTracker(window=3)
    short.add([10.0])
    labels = [line.get_label() for line in rl.plot_scores(short).get_lines()]
    assert "mean so far (fewer than 3 episodes)" in labels and "mean of the last 3 episodes" not in labels


def test_a_recorded_episode_holds_frames_hands_and_goals_and_saves_as_a_gif(tmp_path):
    from PIL import Image

    env = rl.ReacherEnv(2, seed=0, max_steps=20)
    recording = rl.record_episode(env, rl.scripted_policy(env), seed=0, every=5, width=64, height=48)
    assert len(recording["frames"]) == 4 and recording["frames"][0].shape == (48, 64, 3)
    assert recording["hand"].shape == (20, 2, 3) and recording["goal"].shape == (20, 2, 3)
    path = tmp_path / "arms.gif"
    rl.save_gif(recording["frames"], path)
    with Image.open(path) as gif:
        assert gif.n_frames == 4 and gif.size == (64, 48)
    with pytest.raises(ValueError, match="frames"):
        rl.save_gif([], path)


# -- the benchmarks (their output, not their speed: timing is for `python reacher_lib.py bench`) --


def test_training_benchmark_splits_the_loop_and_leaves_the_agent_as_it_was():
    config = rl.DDPGConfig(warmup_steps=40, batch_size=16, actor_hidden=(16, 16), critic_hidden=(16, 16),
                           learn_slowdown=2, learn_every_max=8)
    split = rl.benchmark_training(config, max_steps=40)
    for name, updates in (("warmup", 0), ("early", 40), ("late", 40 // 8)):
        part = split[name]
        parts = [part[f"{k}_seconds"] for k in ("physics", "act", "store", "learn")]
        assert all(p >= 0 for p in parts) and part["physics_seconds"] > 0
        assert sum(parts) == pytest.approx(part["episode_seconds"])
        assert 0 < part["physics_share"] < 1 and part["updates"] == updates, name
    assert split["late_episode"] == 7  # episodes 1, 2 at every step, 3-4 every 2, 5-6 every 4, then every 8
    assert split["updates_for_100_episodes"] == 40 + 2 * 20 + 2 * 10 + 94 * 5
    assert 0 < split["physics_share_for_100_episodes"] < 1
    env = rl.ReacherEnv(2, seed=0, max_steps=30)
    agent = rl.DDPGAgent.for_env(env, config, seed=0)
    seconds = rl._timed_steps(env, agent, 60)
    assert agent.updates == 60 - 40 and agent.episodes == 2  # it trained as train() would
    assert seconds["learn"] == pytest.approx(agent.learn_seconds) and seconds["physics"] == pytest.approx(env.step_seconds)


def test_environment_benchmark_reports_the_env_the_bare_physics_and_the_state_read_floor():
    result = rl.benchmark_environment(num_arms=2, steps=10, repeats=1)
    assert result["num_arms"] == 2 and result["steps"] == 10
    for key in ("env_steps_per_second", "bare_physics_steps_per_second", "env_over_bare", "read_over_bare"):
        assert result[key] > 0, key


def test_loops_benchmark_times_each_interval_both_ways_and_restores_torch_threads():
    config = rl.DDPGConfig(warmup_steps=40, batch_size=16, actor_hidden=(16, 16), critic_hidden=(16, 16))
    threads = torch.get_num_threads()
    result = rl.benchmark_loops(config, max_steps=40)
    assert [row["episode"] for row in result["episodes"]] == [
        "warm-up", "learn every 1", "learn every 2", "learn every 4", "learn every 8"]  # slowdown every 30 episodes
    for row in result["episodes"]:
        assert row["overlapped_seconds"] > 0 and row["sequential_seconds"] > 0
        assert row["ratio"] == pytest.approx(row["overlapped_seconds"] / row["sequential_seconds"])
    assert result["worker_start_seconds"] > 0 and result["ratio_for_100_episodes"] > 0
    assert torch.get_num_threads() == threads == result["torch_threads"]["sequential"]
    assert result["torch_threads"]["overlapped"] == rl.learner_threads(True) <= threads


@pytest.mark.parametrize("overlap", [True, False])
def test_a_loops_episode_is_timed_after_a_warm_up_episode_of_its_own(overlap):
    # A run's learning episodes come after a warm-up in a worker already going: so do bench's.
    config = rl.DDPGConfig(warmup_steps=30, batch_size=16, actor_hidden=(16, 16), critic_hidden=(16, 16))
    with rl.ReacherEnv(2, seed=0, max_steps=30) as env:
        agent = rl.DDPGAgent.for_env(env, config, seed=0)
        assert rl._episode_seconds(env, agent, overlap) > 0
    assert agent.episodes == 2 and agent.steps == 60
    assert agent.updates == 30  # the second episode learns every step, from the first's transitions


def test_importing_the_module_sets_torch_to_the_learners_threads():
    out = subprocess.run([sys.executable, "-c", "import reacher_lib, torch; print(torch.get_num_threads())"],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split()[-1] == str(rl.LEARNER_THREADS) == "1"


def test_train_learns_on_the_threads_asked_for_and_gives_torchs_back():
    seen = []

    class Watched(rl.DDPGAgent):
        def learn(self, batch):
            seen.append(torch.get_num_threads())
            return super().learn(batch)

    config = rl.DDPGConfig(warmup_steps=20, batch_size=16, actor_hidden=(16, 16), critic_hidden=(16, 16))
    threads = torch.get_num_threads()
    with rl.ReacherEnv(2, seed=0, max_steps=30) as env:
        for asked in (None, 2):
            seen.clear()
            rl.train(env, Watched.for_env(env, config, seed=0), 1, progress=False, overlap=False, torch_threads=asked)
            assert set(seen) == {asked or rl.learner_threads(False)} and torch.get_num_threads() == threads
        with pytest.raises(ValueError, match="torch_threads"):
            rl.train(env, Watched.for_env(env, config, seed=0), 1, progress=False, overlap=False, torch_threads=0)


def test_learner_benchmark_runs_on_the_threads_asked_for_and_gives_them_back():
    config = rl.DDPGConfig(batch_size=16, actor_hidden=(16, 16), critic_hidden=(16, 16))
    threads = torch.get_num_threads()
    one = rl.benchmark_learner(config, updates=5, repeats=1, threads=1)
    assert one["torch_threads"] == 1 and one["updates_per_second"] > 0
    assert torch.get_num_threads() == threads


def test_bench_summary_takes_the_figures_a_solve_is_judged_by_and_the_recorded_runs(tmp_path):
    result = {"environment": {"env_over_bare": 3.5, "read_over_bare": 1.4},
              "learner_threads": {"1": {"updates_per_second": 400.0}, "2": {"updates_per_second": 500.0}},
              "loops": {"overlapped_minutes_for_100_episodes": 4.0, "sequential_minutes_for_100_episodes": 5.0}}
    runs = {"seed0": (False, 0, 53_000, 300.0), "seed1": (False, 1, 52_000, 330.0), "seed2": (False, 2, 54_000, 360.0),
            "overlapped_seed0": (True, 0, 53_000, 240.0), "overlapped_seed1": (True, 1, 52_000, 231.0)}
    for name, (overlap, seed, updates, wall) in runs.items():
        folder = tmp_path / "default_runs" / name
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({
            "updates": updates, "overlap": overlap, "seed": seed, "wall_seconds": wall, "command": "python reacher_lib.py train",
            "main_busy_seconds": wall / 1.2, "physics_busy_seconds": wall / 1.5}))
    summary = rl.bench_summary(result, notebooks=str(tmp_path))
    assert summary == {
        "env_over_bare": 3.5, "read_over_bare": 1.4, "updates_per_second": {"1 thread": 400.0, "2 threads": 500.0},
        "update_ms_1_thread": 2.5, "minutes_for_100_episodes": {"overlapped": 4.0, "sequential": 5.0},
        "recorded_default_runs": {"updates_per_solve": 53_000.0, "minutes": {"overlapped": 3.925, "sequential": 5.5},
                                  "overlapped_over_sequential": pytest.approx(0.75), "overlapped_over_its_larger_side": 1.2}}
    none = rl.bench_summary(result, notebooks=str(tmp_path / "none"))["recorded_default_runs"]
    assert none["updates_per_solve"] is None and none["overlapped_over_sequential"] is None


def test_scaling_benchmark_has_a_row_per_arm_count_and_plots():
    rows = rl.benchmark_scaling((1, 3), steps=10)
    assert [r["num_arms"] for r in rows] == [1, 3]
    assert all(r["env_episode_seconds"] > 0 and r["learner_episode_seconds"] > 0 for r in rows)
    ax = rl.plot_scaling(rows)
    assert len(ax.lines) == 2 and ax.get_xlabel() == "arms"
    plt.close(ax.figure)


def test_train_reports_the_time_spent_in_physics():
    env = rl.ReacherEnv(2, seed=0, max_steps=20)
    agent = rl.DDPGAgent.for_env(env, rl.DDPGConfig(warmup_steps=10, batch_size=8, actor_hidden=(8,),
                                                    critic_hidden=(8,)), seed=0)
    history = rl.train(env, agent, 2, progress=False)
    assert 0 < history.physics_seconds < history.wall_seconds


def test_plot_networks_draws_the_configured_layers_and_where_the_action_joins():
    import matplotlib.pyplot as plt

    ax = rl.plot_networks(rl.DDPGConfig(actor_hidden=(64, 32), critic_hidden=(256, 128), input_scaling=False))
    texts = [t.get_text() for t in ax.texts]
    assert "linear 64 + relu" in texts and "linear 32 + relu" in texts  # the actor's layers
    assert "join the action\n(256 + 4 = 260)" in texts and "linear 128 + relu" in texts  # the critic's
    assert texts.count("raw: not scaled") == 2
    plt.close(ax.figure)


@pytest.mark.skipif(not hasattr(signal, "SIGALRM"), reason="POSIX signals")
def test_ctrl_c_between_a_replys_length_and_its_body_leaves_the_worker_in_step(monkeypatch):
    """Ctrl-C can land anywhere; in the middle of a message it must wait for the message's end, or
    the pipe is out of step and the training process and its worker wait for each other forever.
    Another thread is alive, as torch's are in training: the signal may reach the process there."""
    env = rl.ReacherEnv(2, seed=0, max_steps=20)
    worker = rl.EnvWorker(env)
    idle = threading.Event()
    threading.Thread(target=idle.wait, daemon=True).start()
    real_read, armed = os.read, [True]

    def read(fd, count):
        data = real_read(fd, count)
        if armed[0] and count == 8:  # a reply's length has been read, its body not yet
            armed[0] = False
            os.kill(os.getpid(), signal.SIGINT)
        return data

    def out_of_step(*_):
        worker.process.kill()  # what still reads from it ends
        raise TimeoutError("the worker's pipe is out of step: a reply was read as another's length")

    previous = signal.signal(signal.SIGALRM, out_of_step)
    signal.alarm(60)  # whatever waits for ever below fails the test instead
    try:
        worker.reset(seed=1)
        monkeypatch.setattr(rl.os, "read", read)
        worker.step_async(np.zeros((2, 4)))
        with pytest.raises(KeyboardInterrupt):
            worker.step_wait()
        monkeypatch.undo()
        obs = worker.reset(seed=2)  # a new episode, as train's next one would start
        assert obs.shape == (2, 33)
    finally:
        idle.set()
        worker.close()
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        env.close()
