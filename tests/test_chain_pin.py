"""A short run of the default chain pinned: the demos it records, the warm start's losses and two online
episodes' losses, so that the ``make demo`` table cannot drift unnoticed.

``make demo``'s numbers move with anything on the chain's path (the expert, the matcher, the renderer,
the SAC update, the order in which random numbers are drawn); each of those moves these figures too. The
values were printed by this test's ``short_chain`` on this project's CPU renderer (Mesa lavapipe) at one
torch thread; a legitimate change to the chain updates them in the same commit and says why.
Regression pins: printed at commit 448d1de, then re-printed when the twin critics became one stacked
ensemble and Adam its fused kernel (``PINNED`` below): each update agrees with the separate critics' to
float rounding (tests/test_sac.py), which over the 300 pretraining steps and two closed-loop episodes
moved the critic losses by 1e-4 to 1.5e-2 relative and the final error by 5e-5; returns, the BC loss
and the demo sums are unchanged."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.rl.sac import SACConfig
from pipeline.rl.train import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import collect_demos  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PINNED = dict(
    state_sum=65.12372589111328, action_sum=7.659239292144775, frames=63,
    bc_loss=0.031874824315309525, critic_loss=0.01868407055735588,
    episodes=[[-30.0, 0.025090796438356242, 1.3149736285209657], [-30.0, 0.2115440630664428, 1.2393208424250284]],
    final_px=43.27463912963867,
)
"""Per online episode: return, mean critic loss, mean actor loss (the actor updates from the 20th)."""


@pytest.fixture(scope="module")
def short_chain(tmp_path_factory) -> dict:
    """The default recipe's collection (3 episodes) and a warm start shortened to seconds."""
    out = tmp_path_factory.mktemp("chain")
    demos = out / "demos"
    collect_demos.main(["--episodes", "3", "--root", str(demos), "--seed", "0"])
    table = LeRobotDataset("local/demos", root=demos).hf_dataset.with_format("numpy")
    result = train(TrainConfig(out=out / "warm", bc_warmstart=True, demos=demos, online_episodes=2, seed=0,
                               eval_every=10, eval_episodes=1, final_eval_episodes=2, max_episode_steps=30,
                               sac=SACConfig(bc_steps=300, critic_pretrain_steps=300, actor_warmup_updates=20)))
    rows = list(csv.DictReader(open(out / "warm" / "train_episodes.csv")))
    return dict(state_sum=float(np.asarray(table["observation.state"]).sum()),
                action_sum=float(np.asarray(table["action"]).sum()), frames=len(table),
                bc_loss=result["warmstart"]["bc_loss"], critic_loss=result["warmstart"]["critic_loss"],
                episodes=[[float(row[k]) for k in ("return", "critic_loss", "actor_loss")] for row in rows],
                final_px=result["eval_median_final_px_error"])


def test_the_short_default_chain_gives_the_pinned_numbers(short_chain):
    """Exact where the chain is deterministic (frames, returns); losses and sums to float32 tolerance."""
    assert short_chain["frames"] == PINNED["frames"]
    assert [e[0] for e in short_chain["episodes"]] == [e[0] for e in PINNED["episodes"]]
    for key in ("state_sum", "action_sum", "bc_loss", "critic_loss", "final_px"):
        assert short_chain[key] == pytest.approx(PINNED[key], rel=1e-5), key
    assert np.allclose(short_chain["episodes"], PINNED["episodes"], rtol=1e-5, atol=0)
