"""The one install command: requirements.txt gives every supported platform one pybullet and a CPU torch."""
import json
import re
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parent.parent
PLATFORMS = {  # what the markers see on each platform the README names
    "Linux x86-64": {"sys_platform": "linux", "platform_machine": "x86_64"},
    "Linux ARM": {"sys_platform": "linux", "platform_machine": "aarch64"},
    "macOS": {"sys_platform": "darwin", "platform_machine": "arm64"},
    "Windows": {"sys_platform": "win32", "platform_machine": "AMD64"},
}
PYTHONS = ("3.11", "3.12", "3.13")


def requirement_lines() -> list[str]:
    lines = (line.split(" #")[0].strip() for line in (ROOT / "requirements.txt").read_text().splitlines())
    return [line for line in lines if line and not line.startswith("#")]


def requirements_on(platform: str, python: str) -> dict[str, Requirement]:
    environment = {**PLATFORMS[platform], "python_version": python, "python_full_version": python + ".0"}
    chosen = {}
    for line in requirement_lines():
        if line.startswith("-"):
            continue
        requirement = Requirement(line)
        if requirement.marker is None or requirement.marker.evaluate(environment):
            assert requirement.name not in chosen, f"two lines of {requirement.name} on {platform}, Python {python}"
            chosen[requirement.name] = requirement
    return chosen


def test_every_platform_and_python_gets_one_pinned_pybullet():
    for platform in PLATFORMS:
        for python in PYTHONS:
            chosen = requirements_on(platform, python)
            pybullets = [name for name in chosen if name in ("pybullet", "pybullet-arm64")]
            assert len(pybullets) == 1, (platform, python, pybullets)
            assert str(chosen[pybullets[0]].specifier).startswith("=="), "pin pybullet: nbval checks its arithmetic"
            assert str(chosen["torch"].specifier) == "==2.13.0"


def test_pybullets_own_wheel_where_it_has_one_and_the_fork_where_it_has_none():
    # pybullet 3.2.7 publishes wheels for Linux x86-64 up to Python 3.11, the fork for the rest
    assert "pybullet" in requirements_on("Linux x86-64", "3.11")
    for platform, python in (("Linux x86-64", "3.12"), ("Linux x86-64", "3.13"), ("macOS", "3.11"),
                             ("Windows", "3.11"), ("Windows", "3.13")):
        assert "pybullet-arm64" in requirements_on(platform, python), (platform, python)


def test_torch_comes_from_the_cpu_index_without_a_second_command():
    assert "--extra-index-url https://download.pytorch.org/whl/cpu" in requirement_lines()


def test_the_dev_container_installs_the_requirements_on_a_supported_python():
    container = json.loads((ROOT / ".devcontainer" / "devcontainer.json").read_text())
    assert "pip install -r requirements.txt" in container["postCreateCommand"]
    python = re.search(r"python:\d+-(3\.\d+)", container["image"]).group(1)
    assert python in PYTHONS
