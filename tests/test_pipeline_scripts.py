"""What ``make demo`` runs (scripts/demo.py) and scripts/sweep.py, end to end at a tiny size, their
tables checked against the numbers they were made from; ``--ray``'s parsing (no Ray needed)."""

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from pictures import is_figure, read_png

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import demo  # noqa: E402
import sweep  # noqa: E402

from pipeline.distributed import with_ray_default  # noqa: E402
from pipeline.evaluation import markdown_table  # noqa: E402
from pipeline.rl.sac import SACAgent  # noqa: E402

TINY_SAC = ["--sac.bc-steps", "200", "--sac.critic-pretrain-steps", "50", "--sac.batch-size", "64",
            "--sac.utd-ratio", "1"]
"""Pretraining and update sizes of the tiny runs."""


def table_rows(markdown: str, first_cell: str) -> list[list[str]]:
    """The cells of every row of a markdown table whose first cell matches ``first_cell`` (a regex)."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in markdown.splitlines()
            if line.startswith("|")]
    return [r for r in rows if re.fullmatch(first_cell, r[0])]


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "report"
    demo.main(["--out", str(out), "--demos", "2", "--online-episodes", "1", "--eval-episodes", "1", "--skip-scratch",
               "--max-episode-steps", "25", *TINY_SAC])
    return out


def test_the_demo_s_report_holds_the_evaluation_it_ran(tiny_demo):
    """The report's table is the evaluation's results.json, every controller in it with one episode each;
    the expert servoes the first held-out seed and the random policy does not; every picture it links
    is a PNG of the servo strip's or the training plot's size."""
    report = (tiny_demo / "README.md").read_text()
    results = json.loads((tiny_demo / "eval" / "results.json").read_text())
    assert list(results) == ["bc_only", "bc_sac", "expert", "ibvs", "random"]
    assert markdown_table(results) in report
    rows = {r[0]: r for r in table_rows(report, r"bc_only|bc_sac|expert|ibvs|random")}
    assert list(rows) == list(results) and {r[1] for r in rows.values()} == {"1"}
    assert rows["expert"][2] == "1.000" and rows["random"][2] == "0.000"
    final_error = json.loads((tiny_demo / "eval" / "final_error.json").read_text())
    median = table_rows(report, r"median \(px\)")[0]
    assert median[1:3] == [f"{final_error['bc_only']['median_px']:.2f}", f"{final_error['bc_sac']['median_px']:.2f}"]
    assert "Demonstrations: 2 expert episodes, success 1.00" in report
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert sum(link.startswith("eval/strip_") for link in links) == len(results)
    assert sum(link.startswith("warm/") for link in links) == 3  # return, alpha loss, success against episodes
    for link in links:
        image = read_png(tiny_demo / link)
        # a strip: the template and 6 frames of 2.3 x 2.6 in; a training plot: 5 x 3.2 in
        assert is_figure(image, 2.3 * 7, 2.6) if link.startswith("eval/strip_") else is_figure(image, 5, 3.2), link
        assert image.std() > 10, f"{link} is blank"


def test_the_sweep_s_tables_are_its_runs_results(tiny_demo, tmp_path):
    """Two seeds one after another on the demo's demonstrations: one run directory each, the per-run table
    the runs' final evaluations, the variant's row their mean and standard deviation."""
    out = tmp_path / "sweep"
    results = sweep.main(["--seeds", "0", "1", "--online-episodes", "1", "--eval-every", "1", "--eval-episodes", "1",
                          "--final-eval-episodes", "1", "--max-episode-steps", "10", "--bc-warmstart", "--demos",
                          str(tiny_demo / "demos"), *TINY_SAC, "--out", str(out)])
    assert list(results) == ["default_seed0", "default_seed1"]
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(results, default=str))
    table = (out / "results.md").read_text()
    for name, result in results.items():
        final = json.loads((out / name / "final_eval.json").read_text())
        assert [f"{final[m]}" for m in sweep.METRICS] == [f"{result[m]}" for m in sweep.METRICS]
        assert table_rows(table, name)[0][1:] == [f"{result.get(m)}" for m in sweep.METRICS]
        assert SACAgent.load(out / name / "agent_bc.pt").counters["bc_steps"] == 200
    [row] = table_rows(table, "default")
    assert row[1] == "2"
    for cell, metric in zip(row[2:], sweep.METRICS):
        values = [r[metric] for r in results.values() if r.get(metric) is not None]
        assert cell == (f"{np.mean(values):.3f} +- {np.std(values):.3f}" if values else "-"), metric
    with pytest.raises(SystemExit, match="already hold runs"):  # a second sweep into the same folder
        sweep.main(["--seeds", "1", "--out", str(out)])


def test_ray_flag_parsing():
    assert with_ray_default(["--ray"]) == ["--ray", "local"]
    assert with_ray_default(["--ray", "--episodes", "2"]) == ["--ray", "local", "--episodes", "2"]
    assert with_ray_default(["--ray", "auto"]) == ["--ray", "auto"]
    assert with_ray_default(["--episodes", "2", "--ray"]) == ["--episodes", "2", "--ray", "local"]
