"""`python reacher_lib.py record`: every recorded run the notebooks read is made again by the
command its summary.json holds, and its files replace the recorded ones."""

import json
import os
import re
import shutil

import numpy as np
import pytest

import reacher_lib as rl

ONE_EPISODE = "python reacher_lib.py train --arms 1 --seed 0 --max-episodes 1 --out runs/demo --threads 1 --no-overlap"


def recorded(tmp_path, command, agent=False):
    """A clone in tmp_path/clone (its module) and a notebooks folder with one recorded run, demo/seed0."""
    root, notebooks = tmp_path / "clone", tmp_path / "notebooks"
    root.mkdir()
    shutil.copy(rl.__file__, root / "reacher_lib.py")
    folder = notebooks / "demo" / "seed0"
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps({"command": command, "solved_at": None}))
    (folder / "scores.csv").write_text("recorded before\n")
    if agent:
        (folder / "agent.pt").write_bytes(b"recorded before")
    return root, notebooks, folder


def test_a_recorded_run_is_made_again_by_its_own_command(tmp_path):
    root, notebooks, folder = recorded(tmp_path, ONE_EPISODE, agent=True)
    said = []
    assert rl.recorded_runs(str(notebooks)) == ["demo/seed0"]
    assert rl.record_runs(["demo/seed0"], jobs=1, notebooks=str(notebooks), root=str(root), say=said.append) == ["demo/seed0"]
    rows = (folder / "scores.csv").read_text().splitlines()
    assert rows[0].startswith("episode,score") and len(rows) == 2  # one episode, made now
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["command"] == ONE_EPISODE + " --quiet" and summary["episodes"] == 1
    assert rl.DDPGAgent.from_checkpoint(folder / "agent.pt").episodes == 1  # the folder kept an agent: the new one
    assert said[0] == f"record: demo/seed0: {ONE_EPISODE} --quiet"
    assert "made again" in said[-1] and "not solved" in said[-1]


def test_one_command_recorded_in_two_folders_is_made_for_each_one_after_the_other(tmp_path):
    root, notebooks, folder = recorded(tmp_path, ONE_EPISODE)
    twin = notebooks / "demo" / "twin"
    shutil.copytree(folder, twin)
    said = []
    made = rl.record_runs(["demo/seed0", "demo/twin"], jobs=2, notebooks=str(notebooks), root=str(root), say=said.append)
    assert made == ["demo/seed0", "demo/twin"]  # both write runs/demo: the second waits for the first
    assert said[1].startswith("record: demo/seed0 made again") and said[2].startswith("record: demo/twin: ")
    def scores(path):  # the run's numbers, without the seconds its episodes took
        return [row.split(",")[:-len(rl.TIMED_PARTS)] for row in path.read_text().splitlines()]
    assert scores(folder / "scores.csv") == scores(twin / "scores.csv") and len(scores(folder / "scores.csv")) == 2


def test_a_failed_run_keeps_its_recorded_files_and_is_named(tmp_path):
    root, notebooks, folder = recorded(tmp_path, ONE_EPISODE + " --set gamma=2")
    with pytest.raises(RuntimeError, match="demo/seed0"):
        rl.record_runs(["demo/seed0"], jobs=1, notebooks=str(notebooks), root=str(root), say=lambda line: None)
    assert (folder / "scores.csv").read_text() == "recorded before\n"


def test_a_summary_without_a_train_command_is_refused(tmp_path):
    root, notebooks, _ = recorded(tmp_path, "python other.py")
    with pytest.raises(ValueError, match="expected a command `python reacher_lib.py train"):
        rl.record_runs(["demo/seed0"], notebooks=str(notebooks), root=str(root))


def test_record_lists_every_recorded_run_of_the_notebooks_and_refuses_unknown_ones(capsys):
    rl.main(["record", "--list"])
    listed = capsys.readouterr().out.splitlines()
    assert any(line.startswith("default_runs/seed0: python reacher_lib.py train --seed 0") for line in listed)
    assert sum(line.startswith("failure_modes/") for line in listed) == 27  # 9 settings, 3 seeds each
    assert sum(line.startswith("default_runs/") for line in listed) == 8  # seeds 0-4 sequential, 0-2 overlapped
    with pytest.raises(SystemExit) as stop:
        rl.main(["record", "no_such_runs"])
    assert stop.value.code == 2 and "see `record --list`" in capsys.readouterr().err


def test_the_readme_results_table_is_what_the_recorded_default_runs_hold():
    with open(os.path.join(rl.MODULE_FOLDER, "README.md")) as f:
        readme = f.read()
    rows = re.findall(r"^\| (\d) \| (sequential|overlapped) \| (\d+) \| (\d+) \| ([\d.]+) \| ([\d,]+) \| (\d+) MiB \|$",
                      readme, re.MULTILINE)
    assert len(rows) == 8, "the README's results table has a row for each recorded default run"
    for seed, loop, solved_at, first30, minutes, updates, memory in rows:
        folder = os.path.join(rl.NOTEBOOKS, "default_runs", f"seed{seed}" if loop == "sequential" else f"overlapped_seed{seed}")
        with open(os.path.join(folder, "summary.json")) as f:
            summary = json.load(f)
        scores = np.loadtxt(os.path.join(folder, "scores.csv"), delimiter=",", skiprows=1, usecols=1)
        assert (summary["overlap"], summary["seed"]) == (loop == "overlapped", int(seed))
        assert summary["solved_at"] == int(solved_at) and int(np.argmax(scores >= 30)) + 1 == int(first30)
        assert f"{summary['wall_seconds'] / 60:.2f}" == minutes and f"{summary['updates']:,}" == updates
        assert round(summary["peak_memory_mib"]) == int(memory)
