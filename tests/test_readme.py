"""The README is true: every ``scripts/*.py`` command it shows exists, takes ``--help`` and knows
every flag the README gives it; the cheap ones run for real as written."""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CHEAP = {"servo_strip.py"}
"""Scripts whose README command finishes in seconds: run as written (outputs redirected to a
temporary directory)."""


def readme_commands() -> list[list[str]]:
    """Shell words of every command in the README's ``bash`` blocks that runs a ``scripts/*.py``."""
    text = (REPO / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if any(re.fullmatch(r"scripts/(?:bench/)?\w+\.py", w) for w in words):
                commands.append(words)
    return commands


COMMANDS = readme_commands()


def script_of(words: list[str]) -> str:
    return next(w for w in words if re.fullmatch(r"scripts/(?:bench/)?\w+\.py", w))


def test_readme_shows_the_entry_points():
    shown = {Path(script_of(c)).name for c in COMMANDS}
    assert {"collect_demos.py", "train_sac.py", "evaluate.py", "servo_strip.py"} <= shown
    for words in COMMANDS:
        assert words[0] == ".venv/bin/python", f"run scripts with the project's venv: {' '.join(words)}"


@pytest.fixture(scope="module")
def help_texts() -> dict[str, str]:
    texts = {}
    for script in sorted({script_of(c) for c in COMMANDS}):
        result = subprocess.run([sys.executable, script, "--help"], cwd=REPO, capture_output=True, text=True,
                                timeout=300)
        assert result.returncode == 0, f"{script} --help failed:\n{result.stderr[-2000:]}"
        texts[script] = result.stdout
    return texts


@pytest.mark.parametrize("words", COMMANDS, ids=lambda words: " ".join(words[1:4]))
def test_every_flag_in_the_readme_exists(words, help_texts):
    help_text = help_texts[script_of(words)]
    for flag in (w.split("=")[0] for w in words if w.startswith("--")):
        assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", help_text), \
            f"README: {' '.join(words)}\n{flag} is not an option of {script_of(words)}"


@pytest.mark.parametrize("words", [c for c in COMMANDS if Path(script_of(c)).name in CHEAP],
                         ids=lambda words: " ".join(words[1:4]))
def test_cheap_commands_run_as_written(words, tmp_path):
    command = [sys.executable, *words[1:], "--out", str(tmp_path)]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["success"] and Path(summary["strip"]).stat().st_size > 0
    assert "Traceback" not in result.stderr and "Svt[info]" not in result.stderr
