"""reacher_lib.py reads top to bottom, a section at a time, as its docstring promises."""

import ast
import functools
import pathlib
import re

import reacher_lib as rl

SOURCE = pathlib.Path(rl.__file__).read_text()
TREE = ast.parse(SOURCE)
LIBRARIES = {"pb", "torch", "np", "nn", "F", "sys", "os", "math", "ctypes", "gymnasium", "plt"}


@functools.cache
def section_starts() -> tuple[tuple[int, int], ...]:
    """(line, number) of each "# N. Title" banner."""
    return tuple((i + 1, int(m.group(1))) for i, line in enumerate(SOURCE.splitlines())
                 if (m := re.match(r"# (\d+)\. ", line)))


def section_of(line: int) -> int:
    return max([number for start, number in section_starts() if start <= line], default=0)


def test_sections_are_numbered_in_order_as_the_docstring_lists_them():
    numbers = [number for _, number in section_starts()]
    assert numbers == list(range(1, len(numbers) + 1))
    listed = re.findall(r"^(\d+)\. ", rl.__doc__, flags=re.M)
    assert [int(n) for n in listed] == numbers


def test_each_section_uses_only_names_defined_above_it():
    defined = {}
    for node in TREE.body:
        names = [node.name] if isinstance(node, (ast.FunctionDef, ast.ClassDef)) else \
            [t.id for t in getattr(node, "targets", [getattr(node, "target", None)]) if isinstance(t, ast.Name)]
        for name in names:
            defined.setdefault(name, section_of(node.lineno))
    later = [(getattr(node, "name", node.lineno), n.id) for node in TREE.body for n in ast.walk(node)
             if isinstance(n, ast.Name) and defined.get(n.id, 0) > section_of(node.lineno)]
    assert later == []


def test_no_code_reaches_into_another_objects_private_attributes():
    reaching = []
    for node in TREE.body:
        own = {"self", "cls", getattr(node, "name", None)}
        for n in ast.walk(node):
            if isinstance(n, ast.Attribute) and n.attr.startswith("_") and not n.attr.startswith("__") \
                    and n.attr not in ("_fields", "_replace"):  # a NamedTuple's public API
                if not (isinstance(n.value, ast.Name) and n.value.id in own | LIBRARIES):
                    reaching.append((n.lineno, ast.unparse(n)))
    assert reaching == []


def test_no_function_or_method_is_longer_than_a_screen_of_80_lines():
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(TREE)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80]
    assert long == []


def test_the_agent_is_ddpg_in_named_steps_and_the_head_start_lives_with_the_overlapped_loop():
    """DDPGAgent, read after notebook 05: at most 220 lines, no generator pausing an update, and
    `learn` is its three named steps; the overlapped loop's head start is a class of its own in the
    training section, which the agent never mentions."""
    classes = {n.name: n for n in TREE.body if isinstance(n, ast.ClassDef)}
    agent = classes["DDPGAgent"]
    assert agent.end_lineno - agent.lineno + 1 <= 220
    assert not any(isinstance(n, (ast.Yield, ast.YieldFrom)) for n in ast.walk(agent))
    learn = next(n for n in agent.body if isinstance(n, ast.FunctionDef) and n.name == "learn")
    called = [n.func.attr for n in ast.walk(learn) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)]
    assert called == ["learn_critic", "learn_actor", "update_targets"]
    training = max(number for line, number in section_starts() if "Training" in SOURCE.splitlines()[line - 1])
    assert section_of(classes["HeadStart"].lineno) == training
    assert "HeadStart" not in ast.get_source_segment(SOURCE, agent) and "ahead" not in ast.get_source_segment(SOURCE, agent)


def test_the_exercises_checkers_share_one_section_after_training():
    checkers = {n.name: section_of(n.lineno) for n in TREE.body if isinstance(n, ast.FunctionDef)
                and (n.name.startswith("check_") or n.name in ("_exercise", "_loss_exercise_agent"))}
    training = max(number for line, number in section_starts() if "Training" in SOURCE.splitlines()[line - 1])
    assert len(checkers) >= 9 and set(checkers.values()) == {training + 1}
