"""The online-RL study's bookkeeping (scripts/bench/online_rl_study.py): its cells, intervals, table and
curves, on rows of the shape its runs produce (the runs themselves are the study's, not the suite's)."""

import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts" / "bench"))
import online_rl_study  # noqa: E402


def row(demos: int, seed: int, bc: float, sac: float) -> dict:
    curve = [dict(online_episodes=e, success_rate=bc + (sac - bc) * e / 40, median_final_px_error=2.0 - e / 40)
             for e in (0, 20, 40)]
    return dict(variant="realistic", demonstrator="expert", demos=demos, seed=seed, bc_success=bc, sac_success=sac,
                bc_px=1.0, bc_steps=20.0, sac_px=0.5, sac_steps=None if seed == 2 else 15.0, curve=curve)


@pytest.mark.parametrize("cell", ["realistic:expert", "nope:expert:3", "default:oracle:3", "default:expert:0"])
def test_a_malformed_cell_is_refused_naming_the_choices(cell):
    with pytest.raises(ValueError, match="expected VARIANT:DEMONSTRATOR:N"):
        online_rl_study.parse_cell(cell)


def test_the_interval_over_seeds_is_student_t_and_skips_missing_values():
    assert online_rl_study.mean_interval([0.8, 0.9, 1.0]) == "0.90 ± 0.25"  # 4.30 * 0.1 / sqrt(3)
    assert online_rl_study.mean_interval([15.0, 15.0, None]) == "15.00 ± 0.00"
    assert online_rl_study.mean_interval([None]) == "-"


def test_the_table_has_a_line_per_cell_and_the_curves_a_panel_pair_per_demonstrator(tmp_path):
    rows = [row(demos, seed, bc=0.2 * demos, sac=0.95) for demos in (1, 3) for seed in (0, 1, 2)]
    own = {"realistic:expert": dict(success_rate=1.0, median_final_px_error=0.14, median_steps_to_threshold=15.0,
                                    median_bound_steps=9.5)}
    lines = online_rl_study.table(rows, own).splitlines()
    assert len(lines) == 2 + 2 and lines[2].startswith("| realistic | expert | 1 | 3 | 0.20 ± 0.00 | 0.95 ± 0.00 |")
    assert lines[3].endswith("| 1.00 / 0.14 / 15.0 | 9.5 |")
    paths = online_rl_study.save_curves(tmp_path, rows)
    assert [p.name for p in paths] == ["curves_realistic_expert.png"]
    image = matplotlib.image.imread(paths[0])
    assert image.shape[:2] == (396, 1100) and np.ptp(image[..., :3]) > 0.5


def test_the_time_optimal_bound_is_the_larger_image_axis_at_the_speed_limit():
    truth = np.zeros(len(online_rl_study.TRUTH_NAMES))
    truth[online_rl_study.TRUE_ERROR] = 0.3, 0.4  # ||e0|| = 0.5 (64 px)
    truth[online_rl_study.CAMERA_Z], truth[online_rl_study.TARGET_Z] = 0.32, 0.02  # 0.3 m above the target
    speed = 0.005 / 0.3 / np.tan(np.deg2rad(30))  # 5 mm per 0.1 s step, 60 degree field of view
    assert online_rl_study.bound_steps(truth) == pytest.approx((0.5 / np.sqrt(2) - 0.1) / speed)  # ~7.5 steps
    truth[online_rl_study.TRUE_ERROR] = 0.05, 0.0  # already within the threshold
    assert online_rl_study.bound_steps(truth) == 0.0
