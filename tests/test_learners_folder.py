"""The learner's folder that `python reacher_lib.py exercises` writes: it runs wherever it is moved,
without the clone, and a checker's verdict reads as one line."""

import os
import pathlib
import shutil
import subprocess
import sys

import nbclient
import nbformat

import reacher_lib as rl

ROOT = pathlib.Path(rl.__file__).parent


def without_the_clone() -> dict:
    """The environment of a process that can import reacher_lib only from its own folder."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env["OMP_NUM_THREADS"] = "1"
    return env


def test_a_moved_exercises_folder_runs_without_the_clone_it_came_from(tmp_path):
    clone = tmp_path / "clone"  # a copy of the clone, deleted once it has written the folder
    clone.mkdir()
    for name in ("reacher_lib.py", "requirements.txt"):
        shutil.copy2(ROOT / name, clone)
    shutil.copytree(ROOT / "notebooks", clone / "notebooks", ignore=shutil.ignore_patterns(".ipynb_checkpoints"))
    done = subprocess.run([sys.executable, "reacher_lib.py", "exercises", "--out", "handed_out"], cwd=clone,
                          capture_output=True, text=True, timeout=120, env=without_the_clone())
    assert done.returncode == 0, done.stderr
    folder = tmp_path / "elsewhere" / "handed_out"
    shutil.move(clone / "handed_out", folder)
    shutil.rmtree(clone)
    assert (folder / "reacher_lib.py").read_text() == (ROOT / "reacher_lib.py").read_text()
    for name in ("default_runs", "failure_modes", "one_arm_runs", "trained_agent.pt", "requirements.txt"):
        assert (folder / name).exists(), name
    assert str(clone) not in "".join(path.read_text() for path in folder.glob("*.ipynb"))
    guide = (folder / "README.md").read_text()  # the learner's own front page: no links into the clone
    assert "00_start_here.ipynb" in guide and "notebooks/" not in guide and "answers" not in guide
    # nothing in it points at the answers' notebooks or holds the teachers' section
    reference = (folder / "REFERENCE.md").read_text()
    assert not any(heading in reference for heading in rl.NOT_FOR_LEARNERS), rl.NOT_FOR_LEARNERS
    assert "#for-teachers" not in reference and "../notebooks" not in reference and "notebooks/" not in reference
    assert "## One arm" in reference and "## Commands" in reference  # the rest is the learner's too
    for path in folder.glob("*.ipynb"):
        prose = "".join("".join(cell["source"]) for cell in nbformat.read(path, as_version=4).cells
                        if cell.cell_type == "markdown")
        assert "notebooks/" not in prose and "answers' copy" not in prose and "the clone" not in prose, path.name
    # the first notebook, and one that reads recorded runs, give their stored outputs there
    done = subprocess.run([sys.executable, "-m", "pytest", "--nbval", "--nbval-current-env", "-p", "no:cacheprovider",
                           "-q", "00_start_here.ipynb", "12_appendix_the_overlapped_loop.ipynb"], cwd=folder,
                          capture_output=True, text=True, timeout=600, env=without_the_clone())
    assert done.returncode == 0, done.stdout[-3000:]
    # and its module's commands find the shipped agent beside it
    done = subprocess.run([sys.executable, "reacher_lib.py", "evaluate", "--episodes", "1", "--quiet"], cwd=folder,
                          capture_output=True, text=True, timeout=300, env=without_the_clone())
    assert done.returncode == 0 and done.stdout.startswith("the shipped agent, 1 episode(s)"), done.stderr


def test_a_checkers_verdict_shows_in_jupyter_as_one_line_without_the_checkers_frames():
    cells = [f"import sys\nsys.path.insert(0, {str(ROOT)!r})\nimport reacher_lib as rl",
             "def soft_update(local, target, tau):\n    raise NotImplementedError('not written yet: the soft update')\n"
             "rl.check_soft_update(soft_update)",
             "def soft_update(local, target, tau):\n    pass\nrl.check_soft_update(soft_update)",
             "def soft_update(local, target, tau):\n    layers = [1, 2]\n    return layers[5]\n"
             "rl.check_soft_update(soft_update)"]
    notebook = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(source) for source in cells])
    nbclient.NotebookClient(notebook, timeout=300, allow_errors=True, kernel_name="python3").execute(
        env=without_the_clone())
    blank, wrong, crash = ([o for o in cell.outputs if o.output_type == "error"] for cell in notebook.cells[1:])
    assert blank[0].traceback == ["CheckFailed: check_soft_update: not written yet: the soft update"]
    assert wrong[0].traceback == [f"CheckFailed: {wrong[0].evalue}"]  # one line: what is wrong, in words
    assert wrong[0].evalue.startswith("check_soft_update: tau = 0.1: ")
    # the learner's code raised: its own frames come first, and none from inside the module
    lines = "\n".join(crash[0].traceback)
    assert "return layers[5]" in lines and "reacher_lib.py" not in lines
    assert crash[0].traceback[-1] == f"CheckFailed: {crash[0].evalue}" and "it raised IndexError" in crash[0].evalue
