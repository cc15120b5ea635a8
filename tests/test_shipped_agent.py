"""The trained agent shipped in notebooks/ and the command line around it."""

import dataclasses
import json
import os
import pathlib
import re
import subprocess
import sys

import pytest
import torch

import reacher_lib as rl

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_cli(*args, timeout=600):
    return subprocess.run([sys.executable, os.path.join(ROOT, "reacher_lib.py"), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_shipped_agent_scores_over_30_on_unseen_goals():
    agent = rl.DDPGAgent.from_checkpoint(rl.SHIPPED_CHECKPOINT)
    with rl.ReacherEnv(20, seed=0) as env:
        scores = rl.evaluate(env, rl.greedy_policy(agent), episodes=2, seed=987_654)  # training used seed 0
    assert scores.mean() >= 30.0
    assert os.path.getsize(rl.SHIPPED_CHECKPOINT) < 500_000


def test_cli_evaluate_prints_one_json_object_with_the_mean_score():
    done = run_cli("evaluate", "--episodes", "1", "--seed", "31", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["mean_score"] >= 30.0 and result["episodes"] == 1


def test_cli_rejects_bad_arguments_with_a_usage_line():
    # the process itself (tests/test_command_line.py checks each refusal in this one)
    done = run_cli("evaluate", "--episodes", "zero")
    assert done.returncode == 2 and "usage:" in done.stderr and "positive integer" in done.stderr


def test_cli_says_in_one_line_when_a_checkpoint_is_missing_or_foreign(tmp_path):
    done = run_cli("evaluate", str(tmp_path / "missing.pt"))
    assert done.returncode != 0 and done.stderr.strip().count("\n") == 0 and "no checkpoint" in done.stderr
    foreign = tmp_path / "foreign.pt"
    foreign.write_text("hello")
    done = run_cli("render", str(foreign), "--out", str(tmp_path / "x.gif"))
    assert done.returncode != 0 and done.stderr.strip().count("\n") == 0 and "not a reacher_lib" in done.stderr
    old = tmp_path / "old.pt"  # an agent trained on the arm with the cap after the step (Reacher-v1)
    state = rl.DDPGAgent(33, 4, 20).state_dict(optimizers=False)
    state["dynamics"] = 1
    torch.save(state, old)
    done = run_cli("evaluate", str(old))
    assert done.returncode != 0 and done.stderr.strip().count("\n") == 0 and "dynamics version 1" in done.stderr


def test_cli_render_writes_a_gif(tmp_path):
    from PIL import Image

    out = tmp_path / "arms.gif"
    done = run_cli("render", "--out", str(out), "--steps", "20", "--every", "10")
    assert done.returncode == 0, done.stderr
    with Image.open(out) as gif:
        assert gif.n_frames == 2


def test_cli_train_writes_its_outputs(tmp_path):
    # two short episodes of the real command: the files and their fields, not the learning (so seldom)
    done = run_cli("train", "--seed", "3", "--max-episodes", "2", "--out", str(tmp_path), "--quiet",
                   "--set", "batch_size=128", "--set", "noise=gaussian", "--set", "learn_every=10", "--threads", "1",
                   timeout=900)
    assert done.returncode == 0, done.stderr
    for name in ("checkpoint.pt", "agent.pt", "scores.csv", "scores.png", "summary.json"):
        assert (tmp_path / name).exists(), name
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["seed"] == 3 and summary["solved_at"] is None
    assert summary["config"]["batch_size"] == 128 and summary["config"]["noise"] == "gaussian"
    assert summary["config"]["gamma"] == rl.DDPGConfig().gamma and summary["wall_seconds"] > 0
    assert summary["torch_threads"] == 1 and "--set batch_size=128" in summary["command"]
    rows = (tmp_path / "scores.csv").read_text().splitlines()
    assert rows[0].startswith("episode,score,window_mean,arm_0") and len(rows) == 3
    assert summary["resumed"] is False and summary["window"] == 100 and summary["peak_memory_mib"] > 100
    assert summary["overlap"] is True  # the default: the arms step in a worker process
    assert summary["max_episodes"] == 2  # what --resume goes on with
    assert summary["machine"] == rl.machine() and summary["machine"]["torch"] == torch.__version__
    if os.path.exists("/proc/cpuinfo") and "cpu family" in pathlib.Path("/proc/cpuinfo").read_text():  # Linux on x86
        assert re.search(r"\(family \d+, model \d+\)$", summary["machine"]["cpu"])  # which of a name's generations
    assert done.stdout.splitlines()[-2:] == [  # how to score and watch what it wrote
        f"score your agent without noise: python reacher_lib.py evaluate {tmp_path / 'agent.pt'}",
        f"watch it: python reacher_lib.py render {tmp_path / 'agent.pt'} --out {tmp_path / 'arms.gif'}"]
    # --resume DIR goes on from DIR/checkpoint.pt, with the run's own configuration; here in one process
    done = run_cli("train", "--resume", str(tmp_path), "--max-episodes", "3", "--quiet", "--threads", "1",
                   "--no-overlap", timeout=900)
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 3 and summary["resumed"] is True and summary["config"]["batch_size"] == 128
    assert summary["config"]["learn_every"] == 10
    assert summary["seed"] == 3  # the run's own seed, which the checkpoint records
    assert summary["overlap"] is False and "--no-overlap" in summary["command"]
    assert len((tmp_path / "scores.csv").read_text().splitlines()) == 4


def test_cli_train_refuses_bad_folders_in_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    done = run_cli("train", "--max-episodes", "1", "--out", str(blocker / "run"), "--quiet")
    assert done.returncode == 1 and done.stderr.strip().count("\n") == 0 and "cannot write" in done.stderr
    done = run_cli("train", "--resume", str(tmp_path), "--quiet")
    assert done.returncode == 1 and done.stderr.strip().count("\n") == 0 and "nothing to resume" in done.stderr


def _children_of(parent: int) -> list[int]:
    found = []
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{entry}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == parent:
                    found.append(int(entry))
        except OSError:
            continue
    return found


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads the process table from /proc")
def test_cli_train_stops_at_ctrl_c_saves_and_exits_130(tmp_path):
    import signal
    import time

    process = subprocess.Popen([sys.executable, os.path.join(ROOT, "reacher_lib.py"), "train", "--out", str(tmp_path),
                                "--quiet", "--threads", "1", "--max-episodes", "50"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               # a job started in the background inherits SIGINT ignored: undo that, as a shell would
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not _children_of(process.pid) and time.monotonic() < deadline:  # past the imports: the worker starts
        time.sleep(0.1)
    time.sleep(4)  # into the first episodes
    workers = _children_of(process.pid)
    assert len(workers) == 1  # the physics worker
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=300)
    assert process.returncode == 130, err
    assert not any(os.path.exists(f"/proc/{pid}") for pid in workers)  # it ended with the run: no orphan
    assert "--resume" in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] is True and (tmp_path / "checkpoint.pt").is_file()


def test_cli_render_makes_a_missing_folder_and_refuses_an_unwritable_one(tmp_path):
    out = tmp_path / "new" / "folder" / "arms.gif"
    done = run_cli("render", "--out", str(out), "--steps", "10", "--every", "10")
    assert done.returncode == 0, done.stderr
    assert out.is_file()
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):  # root writes anywhere: use a path under a file instead
            target = tmp_path / "a_file"
            target.write_text("x")
            bad = str(target / "arms.gif")
        else:
            bad = str(locked / "arms.gif")
        done = run_cli("render", "--out", bad, "--steps", "10")
        assert done.returncode != 0 and done.stderr.strip().count("\n") == 0 and "cannot write" in done.stderr
    finally:
        locked.chmod(0o700)


def test_cli_refuses_a_plain_pickle_without_torchs_warning(tmp_path):
    import pickle

    path = tmp_path / "pickled.pt"
    with open(path, "wb") as f:
        pickle.dump({"format": "reacher_lib.agent/1"}, f, protocol=5)
    done = run_cli("evaluate", str(path))
    assert done.returncode != 0 and done.stderr.strip().count("\n") == 0, done.stderr
    assert "not a reacher_lib checkpoint" in done.stderr and "Warning" not in done.stderr


def test_cli_train_on_one_arm(tmp_path):
    # the original's one-arm version from the command line: the same files, one arm's column
    done = run_cli("train", "--arms", "1", "--seed", "2", "--max-episodes", "2", "--out", str(tmp_path), "--quiet",
                   "--set", "warmup_steps=200", "--set", "batch_size=64", "--threads", "1", timeout=600)
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["num_arms"] == 1 and summary["episodes"] == 2 and summary["updates"] > 0
    header = (tmp_path / "scores.csv").read_text().splitlines()[0]
    assert header == "episode,score,window_mean,arm_0,critic_loss,mean_q," + ",".join(f"{part}_seconds" for part in rl.TIMED_PARTS)
    assert rl.DDPGAgent.from_checkpoint(tmp_path / "agent.pt").num_arms == 1
    assert summary["overlap"] is True
    # one arm trains with ONE_ARM_SETTINGS unless told otherwise, and a --set goes on top of them
    as_json = lambda config: json.loads(json.dumps(dataclasses.asdict(config)))
    assert summary["config"] == as_json(rl.DDPGConfig(**{**rl.ONE_ARM_SETTINGS, "warmup_steps": 200, "batch_size": 64}))
    assert summary["config"] != as_json(rl.DDPGConfig(warmup_steps=200, batch_size=64))


def test_the_recorded_one_arm_runs_are_train_arms_1_with_one_arm_settings_and_every_seed_solves():
    # the reference's one-arm results are what `train --arms 1` does: its settings, its budget
    as_json = json.loads(json.dumps(dataclasses.asdict(rl.DDPGConfig(**rl.ONE_ARM_SETTINGS))))
    solved, first_30 = [], []
    for seed in (0, 1, 2):
        folder = os.path.join(ROOT, "notebooks", "one_arm_runs", f"seed{seed}")
        with open(os.path.join(folder, "summary.json")) as f:
            summary = json.load(f)
        assert summary["num_arms"] == 1 and summary["seed"] == seed and summary["config"] == as_json
        assert summary["command"].startswith(f"python reacher_lib.py train --arms 1 --seed {seed} ")
        assert "--set" not in summary["command"] and "--max-episodes" not in summary["command"]
        with open(os.path.join(folder, "scores.csv")) as f:
            scores = [float(line.split(",")[1]) for line in f.read().splitlines()[1:]]
        solved.append(summary["solved_at"])
        first_30.append(next(i + 1 for i, score in enumerate(scores) if score >= 30))
        assert len(scores) == summary["solved_at"] <= rl.ONE_ARM_MAX_EPISODES
    assert sorted(first_30)[1] <= 600  # as twenty arms per transition, a median of 600,000 or fewer
    with open(os.path.join(ROOT, "notebooks", "REFERENCE.md")) as f:  # the reference's one-arm table is these runs
        rows = re.findall(r"^\| (\d) \| (\d+) \| (\d+) \| ([\d.]+) \| ([\d,]+) \| (\d+) % \| \d+ MiB \|$", f.read(), re.M)
    assert [(int(a), int(b)) for _, a, b, *_ in rows] == list(zip(solved, first_30))
