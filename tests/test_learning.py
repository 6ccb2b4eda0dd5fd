"""Slow learning check (`make test-all`): the `cpu` recipe learns, judged against its own untrained network.

The run is the first 10,000 gradient steps of the `cpu` recipe (nothing in the recipe depends on the
total budget, so this is exactly the start of a 200k-step run). The check is relative, with no
typed-in target: the trained agent's 95 % lower bound must clear the untrained network's 95 % upper
bound, for both of the paper's metrics, on the same seeded evaluation episodes.
"""
from __future__ import annotations

import pandas as pd
import pytest
import torch

from agents.config import make_config
from agents.network import QNetwork
from agents.policy import RTNPolicy
from agents.run import train
from benchmark.evaluate import evaluate
from benchmark.stats import bootstrap_mean_ci, wilson_ci

STEPS = 10_000
EVAL = dict(uavs=(2, 4, 6), episodes=20, seed=5, progress=False)


def _rates(df: pd.DataFrame) -> dict:
    """Exploration rate (mean, lo, hi) over episodes and return rate (rate, lo, hi) over launched UAVs."""
    return {"exploration_rate": bootstrap_mean_ci(df["exploration_rate"].to_numpy()),
            "return_rate": wilson_ci(int(df["returned"].sum()), int(df["launched"].sum()))}


@pytest.mark.slow
def test_cpu_recipe_beats_its_untrained_network_after_10k_steps(tmp_path):
    cfg = make_config("cpu", total_gradient_steps=STEPS, checkpoint_interval=STEPS, eval_interval=0,
                      eval_episodes=0, save_replay=False, threads=1, device="cpu")
    run = train(cfg, tmp_path / "run", progress=False)
    trained = RTNPolicy.from_checkpoint(run, device="cpu")
    assert trained.meta["gradient_steps"] == STEPS

    torch.manual_seed(cfg.seed)
    untrained = RTNPolicy(QNetwork(cfg.variant), cfg, device="cpu")
    after, before = _rates(evaluate(trained, **EVAL)), _rates(evaluate(untrained, **EVAL))
    for metric in ("exploration_rate", "return_rate"):
        (_, lo, _), (_, _, hi) = after[metric], before[metric]
        print(f"{metric}: trained {after[metric]}, untrained {before[metric]} (value, 95 % lo, hi)")
        assert lo > hi, f"{metric}: trained {after[metric]} does not clear untrained {before[metric]}"
