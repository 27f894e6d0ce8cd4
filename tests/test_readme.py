"""The README is true: every ``scripts/*.py`` command it shows exists and knows every flag the README
gives it; every script (``scripts/bench/`` too) takes ``--help``, all of them in one interpreter; the
cheap commands run for real as written."""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from pictures import is_figure, read_png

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


SCRIPTS = sorted(str(p.relative_to(REPO)) for folder in ("scripts", "scripts/bench") for p in (REPO / folder).glob("*.py")
                 if "__main__" in p.read_text())
"""Every entry point: the user's scripts and the benchmarks."""

HELP_ALL = """
import contextlib, io, json, runpy, sys
texts = {}
for script in sys.argv[1:]:
    sys.path.insert(0, script.rpartition("/")[0])  # as `python SCRIPT` does (kept: the later ones import them)
    sys.argv, printed = [script, "--help"], io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            runpy.run_path(script, run_name="__main__")
    except SystemExit as stop:
        if stop.code not in (0, None):
            raise
    texts[script] = printed.getvalue()
print(json.dumps(texts))
"""
"""``SCRIPT --help`` of each script named, run as ``__main__`` in this one interpreter: {script: help}."""


@pytest.fixture(scope="module")
def help_texts() -> dict[str, str]:
    result = subprocess.run([sys.executable, "-c", HELP_ALL, *SCRIPTS], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, f"--help failed:\n{result.stderr[-3000:]}"
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_every_script_takes_help_and_says_what_it_does(help_texts):
    assert set(help_texts) == set(SCRIPTS) and {"scripts/demo.py", "scripts/sweep.py"} <= set(SCRIPTS)
    assert sum(s.startswith("scripts/bench/bench_") for s in SCRIPTS) >= 6
    for script, text in help_texts.items():
        assert re.search(r"usage: |--help", text) and len(text.splitlines()) >= 3, f"{script} --help:\n{text}"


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
    strip = read_png(Path(summary["strip"]))
    assert summary["success"] and is_figure(strip, 2.3 * 7, 2.6)  # the template and 6 frames spread over the episode
    assert "Traceback" not in result.stderr and "Svt[info]" not in result.stderr
