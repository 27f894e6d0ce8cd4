"""Bad inputs to the user scripts: each exits non-zero with one clear line (the parser's refusals
too: a value outside a flag's choices, a number that is not one, an unknown flag), no traceback, and changes no file. The list is docs/design.md's
"Bad inputs" table."""

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos  # noqa: E402
import evaluate  # noqa: E402
import repair_dataset  # noqa: E402
import sweep  # noqa: E402
import train_sac  # noqa: E402

from pipeline.data import TRUTH_NAMES, DemoWriter, default_state_names  # noqa: E402
from pipeline.data.collect import CollectConfig  # noqa: E402
from pipeline.recipes import RECIPES  # noqa: E402

FRAMES = 4


def write_demos(root: Path, settings: dict) -> None:
    """Two 4-frame episodes of the default variant's schema (noise images: only the files matter here)."""
    rng = np.random.default_rng(0)
    state_size = len(default_state_names(2, RECIPES["default"].history))
    with DemoWriter(root, state_names=default_state_names(2, RECIPES["default"].history), settings=settings) as writer:
        for _ in range(2):
            for t in range(FRAMES):
                image = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
                writer.add_frame(image=image, goal_image=image,
                                 state=rng.normal(size=state_size), truth=np.zeros(len(TRUTH_NAMES)),
                                 action=rng.uniform(-1, 1, 2), reward=0.0, done=t == FRAMES - 1,
                                 truncated=t == FRAMES - 1, success=False)
            writer.end_episode()


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """Inputs good and bad: demos (the default variant's), a copy with a truncated data file, one
    recorded before matchers were configurations, one without the ``next.truncated`` column (an
    older schema), a run directory with a damaged checkpoint, one of another variant, a file."""
    space = tmp_path_factory.mktemp("bad_inputs")
    write_demos(space / "demos", CollectConfig().data_settings())
    shutil.copytree(space / "demos", space / "truncated")
    data = space / "truncated/data/chunk-000/file-001.parquet"
    data.write_bytes(data.read_bytes()[:-200])
    shutil.copytree(space / "demos", space / "old_matcher")
    runs = json.loads((space / "old_matcher/collect_runs.json").read_text())
    runs[-1]["settings"]["matcher"] = "paper"  # how matchers were recorded before their configurations
    (space / "old_matcher/collect_runs.json").write_text(json.dumps(runs))
    shutil.copytree(space / "demos", space / "old_schema")
    info = json.loads((space / "old_schema/meta/info.json").read_text())
    del info["features"]["next.truncated"]
    (space / "old_schema/meta/info.json").write_text(json.dumps(info))
    (space / "damaged_run").mkdir()
    (space / "damaged_run/checkpoint.pt").write_bytes(b"PK\x03\x04 truncated")
    (space / "damaged_run/agent.pt").write_bytes(b"PK\x03\x04 truncated")
    (space / "realistic_run").mkdir()
    (space / "realistic_run/config.json").write_text(json.dumps(dict(variant="realistic", matcher="robust")))
    (space / "realistic_run/agent.pt").write_bytes(b"not read: the variant is refused first")
    (space / "a_file").write_text("not a dataset")
    return space


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


SCRIPTS = {"collect_demos": collect_demos.main, "train_sac": train_sac.main, "evaluate": evaluate.main,
           "sweep": sweep.main, "repair_dataset": repair_dataset.main}

# (script, arguments with {ws} for the workspace, words the message must hold)
CASES = [
    ("collect_demos", "--episodes 0 --root {ws}/new", "--episodes must be >= 1"),
    ("collect_demos", "--episodes -3 --root {ws}/new", "--episodes must be >= 1"),
    ("collect_demos", "--num-envs 0 --root {ws}/new", "--num-envs must be >= 1"),
    ("collect_demos", "--noise -1 --root {ws}/new", "--noise must be >= 0"),
    ("collect_demos", "--resume --overwrite --root {ws}/demos", "exclude each other"),
    ("collect_demos", "--variant nope --root {ws}/new", "--variant 'nope': choose from default"),
    ("collect_demos", "--root {ws}/a_file", "is a file, not a dataset directory"),
    ("collect_demos", "--root {ws}/a_file --overwrite", "is a file, not a dataset directory"),
    ("collect_demos", "--root {ws}/demos", "already exists (a LeRobot dataset). Pass resume=True"),
    ("collect_demos", "--root {ws}/demos --resume --variant realistic",
     "its schema differs from the requested one: action: shape existing (2,), requested (3,)"),
    ("collect_demos", "--root {ws}/old_schema --resume", "its schema differs from the requested one: next.truncated: not in the existing dataset"),
    ("collect_demos", "--root {ws}/truncated --resume --noise 0", "other settings: noise: dataset 0.3, requested 0.0"),
    ("train_sac", "--online-episodes -1 --out {ws}/run", "--online-episodes must be >= 0"),
    ("train_sac", "--num-envs 0 --out {ws}/run", "--num-envs must be >= 1"),
    ("train_sac", "--variant nope", "--variant 'nope': choose from default"),
    ("train_sac", "--bc-warmstart --demos {ws}/nonexistent --out {ws}/run", "is not a LeRobot dataset"),
    ("train_sac", "--bc-warmstart --demos {ws}/truncated --out {ws}/run",
     "repair it to its 1 complete episodes with: python scripts/repair_dataset.py {ws}/truncated"),
    ("train_sac", "--bc-warmstart --demos {ws}/demos --variant realistic --out {ws}/run",
     "recorded with other settings than this agent's: variant 'default' (demos) vs 'realistic' (agent)"),
    ("train_sac", "--bc-warmstart --demos {ws}/old_matcher --out {ws}/run",
     "recorded before matchers were recorded as configurations"),
    ("train_sac", "--resume --out {ws}/run", "--resume: no checkpoint.pt in"),
    ("train_sac", "--resume --out {ws}/damaged_run", "cannot be read (RuntimeError"),
    ("train_sac", "--agent pixels --bc-warmstart --demos {ws}/demos --out {ws}/run", "--agent pixels has no warm start"),
    ("evaluate", "--checkpoint {ws}/nonexistent.pt --out {ws}/eval", "is not a file"),
    ("evaluate", "--checkpoint {ws}/damaged_run/agent.pt --out {ws}/eval", "cannot be loaded as a state agent"),
    ("evaluate", "--checkpoint {ws}/realistic_run/agent.pt --out {ws}/eval",
     "was trained with variant 'realistic', matcher 'robust', this evaluation uses variant 'default'"),
    ("evaluate", "--episodes 0 --out {ws}/eval", "--episodes and --num-envs must be >= 1"),
    ("evaluate", "--explain-failures -1 --out {ws}/eval", "give a count of episodes, >= 0"),
    ("evaluate", "--by-psi --out {ws}/eval", "--by-psi needs a variant with a drawn camera mount"),
    ("evaluate", "--reference nope --out {ws}/eval", "--reference 'nope' is none of the evaluated labels"),
    ("evaluate", "--controllers checkpoint --out {ws}/eval", "controller 'checkpoint' needs --checkpoint PATH"),
    ("sweep", "--bc-warmstart --demos {ws}/truncated --out {ws}/sweep", "python scripts/repair_dataset.py"),
    ("sweep", "--bc-warmstart --demos {ws}/nonexistent --out {ws}/sweep", "is not a LeRobot dataset"),
    ("repair_dataset", "{ws}/nonexistent", "is not a LeRobot dataset"),
    ("repair_dataset", "{ws}/a_file", "is not a LeRobot dataset"),
]
PARSER_CASES = [  # refused by the command-line parser (scripts/_runtime_env.parse_cli), before any script code
    ("collect_demos", "--matcher nope --root {ws}/new", "--matcher 'nope': choose from paper, paper_verified,"),
    ("train_sac", "--agent nope", "--agent 'nope': choose from state, pixels"),
    ("evaluate", "--controllers nope", "--controllers 'nope': choose from"),
    ("evaluate", "--episodes many", "--episodes: invalid literal for int() with base 10: 'many' (see "),
    ("train_sac", "--bogus 3", "unrecognised argument(s) --bogus 3 (see "),
    ("sweep", "--seeds x", "--seeds: Could not find valid parse for arguments: ['x']"),
]
CASES += PARSER_CASES


@pytest.mark.parametrize("script, arguments, words", CASES, ids=[f"{s} {a}" for s, a, _ in CASES])
def test_a_bad_input_exits_with_one_clear_line_and_changes_nothing(workspace, capsys, script, arguments, words):
    before = tree_digest(workspace)
    with pytest.raises(SystemExit) as refused:
        SCRIPTS[script]([word.format(ws=workspace) for word in arguments.split()])
    message = refused.value.code
    assert isinstance(message, str), f"exit status {message!r} without a message"  # a str exits with status 1
    assert message.startswith(f"{script}: ") or message.startswith("--variant"), message
    assert "\n" not in message and words.format(ws=workspace) in message, message
    assert "Traceback" not in capsys.readouterr().err
    assert tree_digest(workspace) == before


@pytest.mark.parametrize("script, arguments", [("collect_demos", "--root {ws}/new"),
                                               ("train_sac", "--out {ws}/run"), ("evaluate", "--out {ws}/eval")])
def test_damaged_weights_are_refused_before_anything_is_written(workspace, tmp_path, monkeypatch, script, arguments):
    from pipeline.perception.weights import seed_mobilenet_v2

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    weights = seed_mobilenet_v2()
    data = bytearray(weights.read_bytes())
    data[len(data) // 3] ^= 0x40
    weights.write_bytes(bytes(data))
    before = tree_digest(workspace)
    with pytest.raises(SystemExit) as refused:
        SCRIPTS[script]([word.format(ws=workspace) for word in arguments.split()])
    message = refused.value.code
    assert message.startswith(f"{script}: {weights} (") and "\n" not in message
    assert message.endswith("restore it: make setup (or: python -m pipeline.perception.weights)")
    assert tree_digest(workspace) == before and weights.read_bytes() == bytes(data)


def test_a_damaged_checkpoint_as_a_command_gives_exactly_one_line_on_stderr(workspace):
    before = tree_digest(workspace)
    process = subprocess.run([sys.executable, str(REPO / "scripts/evaluate.py"), "--checkpoint",
                              str(workspace / "damaged_run/agent.pt"), "--out", str(workspace / "eval")],
                             cwd=REPO, capture_output=True, text=True, timeout=300)
    assert process.returncode == 1 and process.stdout == ""
    assert process.stderr.count("\n") == 1 and process.stderr.startswith("evaluate: --checkpoint "), process.stderr
    assert tree_digest(workspace) == before
