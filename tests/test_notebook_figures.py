"""Every figure about a run that a notebook's prose states is one that a cell of that notebook shows.

A number typed into a markdown cell drifts the day its run is recorded again; a number a cell prints
from the recorded run (its summary.json or scores.csv) cannot. So where a notebook's markdown says
"solved at 104", "first 30 at episode 29", "6.9 minutes", "35.9 %" or "scored 9.4", some stored
output of the same notebook must print that number.
"""

import json
import pathlib
import re

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))

NUMBER = r"\d[\d,]*(?:\.\d+)?"
# More numbers joined to a figure: "at 29, 30 and 29", "15 against 23", "1.4 and 0.8", "0.05-0.2".
CHAIN = rf"(?:\s*(?:,|and|or|against|to|-|/)\s*{NUMBER})*"
# A figure of a run: what was measured, then its number (the chain above carries the ones joined to it).
COUNTS = [
    rf"solved (?:it )?(?:at|by|in) (?:episode )?({NUMBER}{CHAIN})",
    rf"(?:first|then) (?:scores? |scored |scoring )?30 (?:points? )?(?:at|by|from|in) (?:episodes? )?({NUMBER}{CHAIN})",
    rf"(?:scores?|scored|scoring|reached|reaches|climbs? to|averag(?:es|ed|ing)|mean(?: score)?(?: of)?) "
    rf"(?:of |about |only |just |at |near |between |from )?(\d+\.\d+{CHAIN})",
    rf"(\d+\.\d+{CHAIN}) (?:points? )?(?:at|by|in|from) episodes? \d+",
    rf"(?:at|by|in|from|after) episodes? ({NUMBER}{CHAIN})",
    rf"in (?:the first )?({NUMBER}) episodes",
    rf"(\d{{1,3}}(?:,\d{{3}})+) updates",
]
# Times and shares, where even a round number is a measurement.
MEASURES = [
    rf"({NUMBER}{CHAIN}) ?(?:%|percent)",
    rf"({NUMBER}{CHAIN}) (?:minutes?|min|seconds?|s)\b",
]
FIGURE = re.compile("|".join(f"(?:{t})" for t in COUNTS + MEASURES), flags=re.I)
# The task's own constants, not measurements, where they stand for an episode or a score: the
# threshold, the window, the episode's length and ceiling, the arms, the physics step's parts.
CONSTANTS = {"30", "100", "1000", "40", "20", "4", "0.02", "0.08", "0.01", "0.04", "80"}


def markdown_without_code(source: str) -> str:
    """A markdown cell's prose: code blocks, inline code, equations and link targets taken out."""
    source = re.sub(r"```.*?```", " ", source, flags=re.S)
    source = re.sub(r"\$\$.*?\$\$", " ", source, flags=re.S)
    source = re.sub(r"`[^`]*`|\$[^$]*\$", " ", source)
    source = re.sub(r"\]\([^)]*\)", "]", source)
    return re.sub(r"\s+", " ", source.replace("*", ""))


def figures(prose: str) -> list[str]:
    """The numbers of run figures in a passage of prose, as written (thousands' commas dropped)."""
    found = []
    for match in FIGURE.finditer(prose):
        index, chain = next((i, group) for i, group in enumerate(match.groups()) if group)
        for number in re.findall(NUMBER, chain):
            number = number.replace(",", "").rstrip(".")
            if index >= len(COUNTS) or number not in CONSTANTS:
                found.append(number)
    return found


def shown(notebook: dict) -> str:
    """All the text that the notebook's cells show: streams, results, tables; % joined to its number."""
    texts = []
    for cell in notebook["cells"]:
        for output in cell.get("outputs", []):
            if output["output_type"] == "stream":
                texts.append("".join(output["text"]))
            elif "data" in output:
                texts.append("".join(output["data"].get("text/plain", "")))
                texts.append("".join(output["data"].get("text/markdown", "")))
    return re.sub(r"\s+%", "%", "\n".join(texts).replace(",", ""))


def unshown(notebook: dict) -> list[tuple[int, str]]:
    """(cell, figure) for each run figure in the markdown that no stored output of the notebook shows."""
    text = shown(notebook)
    missing = []
    for index, cell in enumerate(notebook["cells"]):
        if cell["cell_type"] != "markdown":
            continue
        for number in figures(markdown_without_code("".join(cell["source"]))):
            if not re.search(rf"(?<![\d.]){re.escape(number)}(?!\d|\.\d)", text):
                missing.append((index, number))
    return missing


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_every_run_figure_in_the_prose_is_one_a_cell_shows(path):
    missing = unshown(json.loads(path.read_text()))
    assert not missing, f"{path.name}: figures in the prose that no cell shows: " + ", ".join(
        f"cell {cell}: {number}" for cell, number in missing)


def test_the_figure_finder_sees_the_forms_the_prose_uses():
    prose = markdown_without_code(
        "Seed 1 `solved` at episode 104; first 30 at 15 against 23. It took 6.9 minutes and ended with "
        "35.9 % of its actions at +-1; scored 9.4 at episode 10, while 2 s of start-up outweigh it. "
        "A window of 100 episodes, `solved_at = 112` in code, at most 40 an episode; about 30 minutes.")
    assert figures(prose) == ["104", "15", "23", "6.9", "35.9", "9.4", "10", "2", "30"]


def test_a_figure_passes_only_where_an_output_prints_it():
    def notebook(prose, printed):
        return {"cells": [{"cell_type": "code", "source": "", "outputs": [{"output_type": "stream", "text": printed}]},
                          {"cell_type": "markdown", "source": prose}]}

    assert unshown(notebook("solved at 104 in 6.9 minutes", "solved at episode 104 in 6.9 minutes")) == []
    assert unshown(notebook("solved at 104", "solved at episode 1040")) == [(1, "104")]
    assert unshown(notebook("with 35.9 % at +-1", "35.9 % of actions")) == []
    assert unshown(notebook("with 35 % at +-1", "35.9 % of actions")) == [(1, "35")]


def test_the_reference_gives_each_notebook_the_run_time_that_notebook_00_prints():
    root = pathlib.Path(__file__).parent.parent
    printed = "".join("".join(o.get("text", "")) for c in json.loads((root / "notebooks" / "00_start_here.ipynb").read_text())["cells"]
                      for o in c.get("outputs", []))
    times = dict(re.findall(r"^(\d\d_\w+?)\s+(\d[\d.]* (?:min|s))$", printed, flags=re.M))
    rows = re.findall(r"^\| \[\d\d · [^]]+\]\((\d\d_\w+)\.ipynb\) \|([^|]*)\|$", (root / "notebooks" / "REFERENCE.md").read_text(),
                      flags=re.M)
    assert len(rows) == len(NOTEBOOKS) and len(times) == len(NOTEBOOKS) - 1
    assert {stem: time.strip() for stem, time in rows if not stem.startswith("00")} == times


def test_the_readme_s_syllabus_lists_every_notebook_with_its_study_time():
    rows = re.findall(r"^\| (\d\d) · [^|]+\|.*\| (\d+) min \|$",
                      (NOTEBOOKS[0].parent.parent / "README.md").read_text(), flags=re.M)
    assert [number for number, _ in rows] == [path.stem[:2] for path in NOTEBOOKS]


HISTORY = re.compile(r"dynamics [12]\b|earlier arm|today's arm|this version|last session|\bsessions?\b|not kept"
                     r"|no longer (?:recorded|kept|holds?)|made again|were committed|used to be", re.I)


def test_the_course_reads_in_short_cells_without_the_packages_history():
    """A markdown cell says one thing (at most 1,500 characters, but for 00's reference section),
    the course's prose stays within 45,000 characters, and it teaches the algorithm, not how the
    package came to be."""
    total, long_cells, narrating = 0, [], []
    for path in NOTEBOOKS:
        for index, cell in enumerate(json.loads(path.read_text())["cells"]):
            if cell["cell_type"] == "markdown":
                text = "".join(cell["source"])
                total += len(text)
                if len(text) > 1500 and not text.startswith("## Reference"):
                    long_cells.append((path.name, index, len(text)))
                narrating += [(path.name, index, m.group(0)) for m in HISTORY.finditer(text)]
    assert long_cells == [] and narrating == []
    assert total <= 45_000, f"the notebooks' markdown holds {total:,} characters"


def test_the_readme_is_a_front_page_and_no_guide_a_learner_opens_tells_the_package_s_history():
    root = NOTEBOOKS[0].parent.parent
    assert len((root / "README.md").read_text().splitlines()) <= 150
    guides = [root / "README.md", *sorted((root / "notebooks").rglob("*.md"))]
    narrating = [(path.name, m.group(0)) for path in guides for m in HISTORY.finditer(path.read_text())]
    assert narrating == []
