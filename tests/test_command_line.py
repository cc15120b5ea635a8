"""The command line as a new user meets it: every option explained, every bad value one clear line
before any work starts, progress on long work, and outputs that say what they show."""

import argparse
import json
import os
import pathlib

import pytest

import reacher_lib as rl

ROOT = pathlib.Path(rl.__file__).parent


def commands() -> dict[str, argparse.ArgumentParser]:
    parser = rl.build_parser()
    choices = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    return dict(choices)


def refused(capsys, *argv) -> str:
    """What `reacher_lib.py argv` says on stderr when it refuses its arguments (exit status 2)."""
    with pytest.raises(SystemExit) as stop:
        rl.main(list(argv))
    assert stop.value.code == 2
    return capsys.readouterr().err


def test_every_option_has_help_that_gives_its_default():
    for name, command in commands().items():
        for action in command._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            text = (action.help or "") % {"default": action.default}
            assert "default" in text or action.required, (name, action.dest, text)


def test_the_reference_s_command_table_names_every_option_and_the_baselines_default():
    reference = (ROOT / "notebooks" / "REFERENCE.md").read_text()
    rows = {line.split("`")[1].split()[0]: line for line in reference.splitlines() if line.startswith("| `")}
    for name, command in commands().items():
        options = [o for a in command._actions if not isinstance(a, argparse._HelpAction) for o in a.option_strings
                   if o.startswith("--")]
        assert name in rows, name
        assert [o for o in options if o not in rows[name]] == [], name
    episodes = rl.build_parser().parse_args(["baselines"]).episodes
    assert f"over {episodes} episodes" in rows["baselines"]


@pytest.mark.parametrize("command", ["train", "evaluate", "render", "baselines"])
def test_a_negative_seed_is_one_argparse_line_naming_what_a_seed_is(capsys, command):
    extra = ["--out", "arms.gif"] if command == "render" else []
    err = refused(capsys, command, "--seed", "-1", *extra)
    assert f"usage: reacher_lib.py {command}" in err
    assert err.splitlines()[-1] == (f"reacher_lib.py {command}: error: argument --seed: expected a seed, a whole"
                                    " number from 0 up, got '-1'")


def test_overestimation_names_a_run_without_an_agent_before_any_work_and_writes_only_a_csv(capsys, tmp_path):
    with pytest.raises(SystemExit) as stop:
        rl.main(["overestimation", str(ROOT / "notebooks"), "--out", str(tmp_path / "o.csv")])
    assert stop.value.code == f"reacher_lib.py: no checkpoint at {ROOT / 'notebooks' / 'agent.pt'}"
    assert "argument --out: expected a file name ending in .csv" in refused(capsys, "overestimation", "run",
                                                                          "--out", "o.txt")
    assert not (tmp_path / "o.csv").exists()


def test_render_writes_only_a_gif_and_bench_plots_only_a_png(capsys):
    for out in ("arms.png", "arms", ".gif"):
        assert "argument --out: expected a file name ending in .gif" in refused(capsys, "render", "--out", out)
    assert "argument --plot: expected a file name ending in .png" in refused(capsys, "bench", "--plot", "s.svg")


def test_bench_checks_its_plot_path_before_it_measures_anything(tmp_path, monkeypatch):
    def measured():
        raise AssertionError("bench measured before it checked --plot")

    for name in ("benchmark_environment", "benchmark_learner", "benchmark_training", "benchmark_loops",
                 "benchmark_scaling"):
        monkeypatch.setattr(rl, name, lambda *args, **kwargs: measured())
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as stop:
        rl.main(["bench", "--plot", str(blocker / "scaling.png")])
    assert "reacher_lib.py: bench --plot: cannot write to" in stop.value.code


def test_bench_names_each_part_on_stderr_as_it_runs_and_sums_them_up(monkeypatch, capsys):
    parts = []
    measured = {"environment": {"env_over_bare": 2.5, "read_over_bare": 1.4}, "learner": {"updates_per_second": 200.0},
                "training": {}, "loops": {"overlapped_minutes_for_100_episodes": 3.0,
                                          "sequential_minutes_for_100_episodes": 4.0}, "scaling": []}
    for name, value in measured.items():
        monkeypatch.setattr(rl, f"benchmark_{name}", lambda *args, name=name, value=value, **kwargs: parts.append(name) or value)
    rl.main(["bench", "--json"])
    out, err = capsys.readouterr()
    assert parts == ["environment", "learner", "learner", "learner", "training", "loops", "scaling"]  # 1 and 2 threads
    result = json.loads(out)
    assert sorted(result) == sorted([*measured, "learner_threads", "summary"])
    assert result["summary"]["env_over_bare"] == 2.5 and result["summary"]["updates_per_second"] == {
        "1 thread": 200.0, "2 threads": 200.0}
    recorded = result["summary"]["recorded_default_runs"]
    assert recorded["updates_per_solve"] > 0 and 0 < recorded["overlapped_over_sequential"] < 1.5  # the recorded default runs'
    for name in [*measured, "learner_threads"]:
        assert f"bench: {name}" in err
    assert "6/6" in err
    rl.main(["bench", "--json", "--quiet"])
    assert capsys.readouterr().err == ""


def test_train_says_value_errors_with_trains_own_usage(capsys, tmp_path):
    err = refused(capsys, "train", "--set", "gamma=2")
    assert "usage: reacher_lib.py train" in err and "train: error: --set: DDPGConfig.gamma must be in [0, 1]" in err
    err = refused(capsys, "train", "--set", "colour=blue")  # the fields it takes, named
    assert "usage: reacher_lib.py train" in err and "FIELD=VALUE" in err and "n_step" in err
    assert "usage: reacher_lib.py train" in refused(capsys, "train", "--max-episodes", "-3")
    for bad in ("0", "101", "two"):
        err = refused(capsys, "train", "--arms", bad, "--quiet")
        assert "usage: reacher_lib.py train" in err and "--arms" in err.splitlines()[-1], bad
    # --resume goes on with the run's own configuration, arms and seed
    for extra in (["--seed", "1"], ["--set", "n_step=1"], ["--arms", "20"]):
        err = refused(capsys, "train", "--resume", str(tmp_path), *extra)
        assert "usage: reacher_lib.py train" in err and "drop --set, --arms and --seed" in err, extra


def test_resume_keeps_the_runs_own_episode_budget(tmp_path, monkeypatch):
    class Budget(Exception):
        pass

    def train(env, agent, max_episodes, **kwargs):
        raise Budget(max_episodes)

    monkeypatch.setattr(rl, "train", train)
    rl.DDPGAgent(33, 4, 2, seed=4).save(tmp_path / "checkpoint.pt")
    (tmp_path / "summary.json").write_text(json.dumps({"max_episodes": 7, "episodes": 3}))
    with pytest.raises(Budget) as budget:
        rl.main(["train", "--resume", str(tmp_path), "--quiet"])
    assert budget.value.args == (7,)
    with pytest.raises(Budget) as budget:  # said again, it wins
        rl.main(["train", "--resume", str(tmp_path), "--max-episodes", "9", "--quiet"])
    assert budget.value.args == (9,)
    (tmp_path / "summary.json").unlink()  # a run that recorded none: the default for its arms
    with pytest.raises(Budget) as budget:
        rl.main(["train", "--resume", str(tmp_path), "--quiet"])
    assert budget.value.args == (rl.MAX_EPISODES,)


def test_evaluate_names_the_agent_it_scored_and_shows_progress(capsys, tmp_path):
    rl.main(["evaluate", "--episodes", "1"])
    out, err = capsys.readouterr()
    assert out.startswith("the shipped agent, 1 episode(s), 20 arms, seed 1000: mean score")
    assert "evaluate" in err and "1000/1000" in err
    mine = tmp_path / "agent.pt"
    rl.DDPGAgent.from_checkpoint(rl.SHIPPED_CHECKPOINT).save(mine, optimizers=False)
    rl.main(["evaluate", str(mine), "--episodes", "1", "--quiet"])
    out, err = capsys.readouterr()
    assert out.startswith(f"{mine}, 1 episode(s)") and err == ""


def test_render_gives_its_score_against_what_its_steps_can_pay(capsys, tmp_path):
    rl.main(["render", "--out", str(tmp_path / "arms.gif"), "--steps", "20", "--every", "10", "--quiet"])
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"wrote {tmp_path / 'arms.gif'}: 2 frames, steps 1 to 20 of 1000; mean score ")
    assert "of at most 0.8 in them (" in line and line.endswith(" an episode at that rate)")


def test_exercises_refuses_to_write_over_the_notebooks_or_without_them(tmp_path, monkeypatch):
    for out in (rl.NOTEBOOKS, os.path.join(rl.NOTEBOOKS, "mine"), rl.MODULE_FOLDER):
        with pytest.raises(SystemExit) as stop:
            rl.main(["exercises", "--out", out])
        assert "would write over the clone's own notebooks and module" in stop.value.code
    assert not os.path.exists(os.path.join(rl.NOTEBOOKS, "mine"))
    monkeypatch.setattr(rl, "NOTEBOOKS", str(tmp_path / "notebooks"))  # a learner's copy of the module
    with pytest.raises(SystemExit) as stop:
        rl.main(["exercises", "--out", str(tmp_path / "exercises")])
    assert "exercises: no notebooks/ beside" in stop.value.code


def test_the_requirements_name_the_gymnasium_id_the_module_registers():
    assert rl.GYMNASIUM_ID in (ROOT / "requirements.txt").read_text()
