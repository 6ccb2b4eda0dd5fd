"""The evaluation harness: determinism, equal starts for every policy, metrics, recorder hooks, CLI."""
from __future__ import annotations

import sys
import types

import numpy as np
import pandas as pd
import pytest

from baselines.frontier import FrontierPolicy
from baselines.random_policy import RandomPolicy
from benchmark.env import Action, Scenario, WorldConfig
from benchmark.evaluate import COLUMNS, evaluate, run_episodes, summarize
from conftest import ScriptedPolicy
from suite.evaluate_cli import main_evaluate
from suite.registry import POLICY_NAMES

A = Action


class SpyPolicy:
    """Records what every begin() saw, then delegates."""

    def __init__(self, inner):
        self.inner, self.name, self.starts = inner, inner.name, []

    def begin(self, state, envs):
        self.starts.append((state.obstacles.copy(), state.landing.copy(), state.position.copy(),
                            state.energy.copy(), state.present.copy(), state.episode_id.copy()))
        self.inner.begin(state, envs)

    def act(self, state, obs):
        return self.inner.act(state, obs)

    def describe(self):
        return self.inner.describe()


class SpyRecorder:
    def __init__(self):
        self.calls = []

    def begin(self, state, envs):
        self.calls.append(("begin", envs.tolist(), state.position.copy()))

    def step(self, prev, new, result, envs):
        self.calls.append(("step", envs.tolist(), new.position.copy()))

    def end(self, state, envs, metrics):
        self.calls.append(("end", envs.tolist(), {k: v.copy() for k, v in metrics.items()}))

    def close(self):
        self.calls.append(("close",))


def tiny_scenario() -> tuple[Scenario, WorldConfig]:
    """8x8, landing cells (0,0) and (1,0); a free pocket (7,7) walled off by obstacles."""
    obstacles = np.zeros((8, 8), dtype=bool)
    obstacles[6, 6] = obstacles[6, 7] = obstacles[7, 6] = True   # [y, x]
    landing = np.zeros((8, 8), dtype=bool)
    landing[0, 0] = landing[0, 1] = True
    return Scenario(obstacles, landing, starts=[(0, 0), (1, 0)], energies=[5, 3]), WorldConfig(size=8)


def test_hand_computed_tiny_episode():
    scenario, config = tiny_scenario()
    # UAV 0: up, up, down, down, land (returns with its last unit). UAV 1: +x three times, runs dry at (4, 0).
    policy = ScriptedPolicy([[A.PLUS_Y, A.PLUS_Y, A.MINUS_Y, A.MINUS_Y, A.LAND], [A.PLUS_X] * 3])
    recorder = SpyRecorder()
    state, m = run_episodes(policy, [scenario], config, recorder=recorder)
    # Explored: x 0..1 x y 0..3 (8 cells) U x 0..5 x y 0..1 (12) = 16. Explorable: all but the pocket (63).
    assert m["exploration_rate"][0] == pytest.approx(16 / 63)
    assert m["coverage_all"][0] == pytest.approx(16 / 64)
    assert (m["returned"][0], m["launched"][0], m["crashed"][0]) == (1, 2, 1)
    assert m["steps"][0] == 5
    assert m["safety_interventions"][0] == 0
    assert m["energy_left_at_landing"][0] == 0
    assert m["penalty_paid"][0] == pytest.approx(-0.2 * 3)   # shortest path (4,0) -> (1,0)
    assert state.position[0, 1].tolist() == [4, 0]
    kinds = [c[0] for c in recorder.calls]
    assert kinds == ["begin"] + ["step"] * 5 + ["end"]
    assert recorder.calls[1][1] == [0] and recorder.calls[-1][2]["returned"].tolist() == [1]


def test_same_seed_gives_an_identical_csv(tmp_path):
    kw = dict(uavs=(2, 3), episodes=5, seed=7, batch_size=2, progress=False)
    a = evaluate(RandomPolicy(3), **kw).to_csv(index=False)
    b = evaluate(RandomPolicy(3), **kw).to_csv(index=False)
    assert a == b
    assert evaluate(RandomPolicy(3), **{**kw, "seed": 8}).to_csv(index=False) != a


def test_random_episodes_do_not_depend_on_the_batch_or_the_other_team_sizes():
    """The random baseline's draws are keyed by (seed, episode, step): a UAV count evaluated alone, or
    in batches of another size, gives the rows it gives beside the others."""
    kw = dict(episodes=4, seed=5, progress=False, world="tight")
    both = evaluate(RandomPolicy(5), uavs=(2, 3), batch_size=4, **kw)
    alone = evaluate(RandomPolicy(5), uavs=(3,), batch_size=3, **kw)
    pd.testing.assert_frame_equal(both[both.uavs == 3].reset_index(drop=True), alone)


def test_rows_columns_and_batching_independence():
    kw = dict(uavs=(2, 4), episodes=5, seed=1, progress=False, world="tight")
    one = evaluate(FrontierPolicy(), batch_size=5, **kw)
    many = evaluate(FrontierPolicy(), batch_size=2, **kw)
    assert list(one.columns) == list(COLUMNS)
    assert len(one) == 10 and one["episode"].tolist() == [0, 1, 2, 3, 4] * 2
    assert set(one["difficulty"]) == {"1,1"} and set(one["world"]) == {"tight"}
    assert set(one["checkpoint_sha256"]) == {""} and set(one["policy"]) == {"frontier"}
    pd.testing.assert_frame_equal(one, many)


def test_every_policy_gets_the_same_episode_starts():
    spies = [SpyPolicy(RandomPolicy(0)), SpyPolicy(FrontierPolicy())]
    for spy in spies:
        evaluate(spy, uavs=(3, 5), episodes=3, seed=2, batch_size=2, progress=False)
    for a, b in zip(*(spy.starts for spy in spies)):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    # A fixed index keeps its map and energies across UAV counts; the smaller team is a prefix.
    seen = {}
    for obstacles, _, position, energy, present, ids in spies[0].starts:
        for e in range(len(ids)):
            seen[int(present[e].sum()), int(ids[e])] = (obstacles[e], position[e], energy[e])
    assert sorted(seen) == [(n, i) for n in (3, 5) for i in range(3)]
    for i in range(3):
        three, five = seen[3, i], seen[5, i]
        np.testing.assert_array_equal(three[0], five[0])
        np.testing.assert_array_equal(three[1][:3], five[1][:3])
        np.testing.assert_array_equal(three[2][:3], five[2][:3])


def test_recorder_factory_is_called_per_uav_count_and_closed():
    made = []

    def factory(n, meta):
        made.append((n, meta, SpyRecorder()))
        return made[-1][2]

    evaluate(RandomPolicy(0), uavs=(2, 3), episodes=3, batch_size=2, recorder=factory, progress=False)
    assert [n for n, _, _ in made] == [2, 3]
    for n, meta, rec in made:
        assert meta["uavs"] == n and meta["policy"]["name"] == "random" and meta["seed"] == 0
        kinds = [c[0] for c in rec.calls]
        ended = [env for c in rec.calls if c[0] == "end" for env in c[1]]
        # two batches (2 + 1 episodes); each episode is summarised once, as soon as it ends
        assert kinds.count("begin") == 2 and sorted(ended) == [0, 0, 1] and kinds[-1] == "close"


def test_summarize_pools_returns_and_bootstraps_exploration():
    df = pd.DataFrame({"policy": "p", "variant": "", "world": "paper", "penalty": "shortest_path",
                       "difficulty": "1,1", "uavs": [2, 2, 2, 3], "exploration_rate": [0.5, 0.5, 0.5, 0.9],
                       "returned": [2, 1, 2, 3], "launched": [2, 2, 2, 3], "crashed": [0, 1, 0, 0],
                       "steps": [10, 20, 30, 40]})
    s = summarize(df)
    assert s["uavs"].tolist() == [2, 3] and s["episodes"].tolist() == [3, 1]
    row = s.iloc[0]
    assert row["return_rate"] == pytest.approx(5 / 6) and row["exploration"] == pytest.approx(0.5)
    assert row["exploration_lo"] == pytest.approx(0.5) and row["return_lo"] < 5 / 6 < row["return_hi"]


# ------------------------------------------------------------------------------------------------
# CLI


def run_cli(capsys, *argv):
    with pytest.raises(SystemExit) as info:
        main_evaluate(list(argv))
    return info.value.code, capsys.readouterr().err


def test_cli_unknown_policy_lists_the_valid_names(capsys):
    code, err = run_cli(capsys, "--policy", "greedy")
    assert code == 2 and "--policy" in err
    assert all(name in err for name in POLICY_NAMES)


@pytest.mark.parametrize("argv,needle", [
    (["--episodes", "0"], "--episodes"),
    (["--uavs", "2", "7"], "--uavs"),
    (["--uavs", "0"], "--uavs"),
    (["--out", "/proc/forbidden/x.csv"], "--out"),
    (["--difficulty", "1", "3"], "--difficulty"),
    (["--penalty", "cubic"], "shortest_path"),
    (["--world", "moon"], "tight"),
    (["--batch-size", "0"], "--batch-size"),
    (["--threads", "-1"], "--threads=-1 must be >= 0"),
    (["--device", "tpu"], "cuda:N"),
    (["--checkpoint", "x.pt"], "does not use checkpoint"),           # a flag the policy does not use
    (["--action-selection", "greedy"], "does not use action_selection"),
    (["--inner", "frontier"], "--inner is an option of --policy half_energy_return"),
])
def test_cli_rejects_bad_input_before_any_work(capsys, argv, needle):
    code, err = run_cli(capsys, "--policy", "random", *argv)
    assert code == 2 and needle in err


def test_cli_names_a_bad_action_selection_and_an_unused_inner_checkpoint(capsys):
    code, err = run_cli(capsys, "--policy", "rtn", "--checkpoint", "x.pt", "--action-selection", "argmax")
    assert code == 2 and "allowed values: greedy, softmax, epsilon" in err
    code, err = run_cli(capsys, "--policy", "half_energy_return", "--inner", "frontier", "--checkpoint", "x.pt")
    assert code == 2 and "half_energy_return with inner 'frontier' does not use checkpoint" in err


def test_cli_refuses_to_overwrite_an_out_file_without_force(capsys, tmp_path):
    out = tmp_path / "r.csv"
    args = ["--policy", "random", "--uavs", "2", "--episodes", "1", "--out", str(out), "--no-progress"]
    assert main_evaluate(args) == 0
    before = out.read_text()
    code, err = run_cli(capsys, *args)
    assert code == 2 and "already exist" in err and "--force" in err and out.read_text() == before
    out.with_name("r_summary.csv").unlink()  # the summary alone is protected too
    out.unlink()
    out.with_name("r_summary.csv").write_text("keep")
    code, err = run_cli(capsys, *args)
    assert code == 2 and "r_summary.csv" in err
    assert main_evaluate(args + ["--force", "--seed", "1"]) == 0 and out.read_text() != before


def test_cli_rtn_without_checkpoint_is_a_clear_error(capsys):
    code, err = run_cli(capsys, "--policy", "rtn")
    assert code == 2 and "--checkpoint" in err


def test_cli_record_without_recording_module(capsys, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "benchmark.recording", None)  # import raises ImportError
    code, err = run_cli(capsys, "--policy", "random", "--record", str(tmp_path / "rec"))
    assert code == 2 and "benchmark.recording" in err


def test_cli_record_creates_one_recorder_per_uav_count(capsys, monkeypatch, tmp_path):
    made = []

    class Recorder(SpyRecorder):
        def __init__(self, path, metadata):
            super().__init__()
            made.append((path, metadata, self))

    monkeypatch.setitem(sys.modules, "benchmark.recording", types.SimpleNamespace(Recorder=Recorder))
    assert main_evaluate(["--policy", "random", "--uavs", "2", "3", "--episodes", "2", "--no-progress",
                          "--record", str(tmp_path / "rec")]) == 0
    assert [p.name for p, _, _ in made] == ["random_uavs2.mcap", "random_uavs3.mcap"]
    assert all(rec.calls[-1] == ("close",) for _, _, rec in made)


def test_cli_smoke_writes_csv_and_summary(capsys, tmp_path):
    out = tmp_path / "new" / "dir" / "random.csv"
    assert main_evaluate(["--policy", "random", "--uavs", "2", "3", "--episodes", "3", "--seed", "4",
                          "--world", "tight", "--out", str(out), "--no-progress"]) == 0
    df = pd.read_csv(out, keep_default_na=False)
    assert list(df.columns) == list(COLUMNS) and len(df) == 6
    summary = pd.read_csv(out.with_name("random_summary.csv"))
    assert summary["uavs"].tolist() == [2, 3] and summary["episodes"].tolist() == [3, 3]
    printed = capsys.readouterr().out
    assert "return %" in printed and "random_summary.csv" in printed


def test_cli_through_the_benchmark_entry_point(capsys, tmp_path):
    from benchmark.__main__ import main
    out = tmp_path / "f.csv"
    assert main(["evaluate", "--policy", "frontier", "--uavs", "2", "--episodes", "2", "--out", str(out),
                 "--no-progress"]) == 0
    assert len(pd.read_csv(out)) == 2


def test_bench_section_quick():
    from suite.bench import bench_eval
    from agents.fast.kernels import kernels, resolve_precision
    from suite.bench import machine

    out = bench_eval(quick=True)
    assert out["frontier_episodes_per_min"] > 0 and out["random_episodes_per_min"] > 0
    assert min(out[f"eval_agent_steps_per_s{k}"] for k in ("", "_bf16", "_fp32")) > 0  # the chosen path, and both
    assert out["eval_precision_chosen"] == resolve_precision("auto")
    for net in ("centering", "none", "global_local"):  # each one-branch network, its convolutions shared or not
        assert min(out[f"eval_agent_steps_per_s_{net}_fp32"][k] for k in ("shared", "per_uav")) > 0
    m = machine()  # every bench output says what it ran on
    assert m["kernels"] == kernels().to_dict() and m["cpu"] and m["cores"] >= 1


def test_bench_help_lists_every_section(capsys):
    from suite.bench import main as bench_main

    with pytest.raises(SystemExit):
        bench_main(["--help"])
    assert "env eval record train" in " ".join(capsys.readouterr().out.split())
    with pytest.raises(SystemExit):
        bench_main(["--only", "nope"])
    assert "allowed values: env, eval, record, train" in capsys.readouterr().err


def test_cli_record_with_the_real_recorder(capsys, tmp_path):
    import benchmark.recording as recording  # mcap is a dependency: an import error must fail, not skip
    out = tmp_path / "r.csv"
    assert main_evaluate(["--policy", "frontier", "--uavs", "3", "--episodes", "3", "--batch-size", "2",
                          "--world", "tight", "--out", str(out), "--record", str(tmp_path / "rec"),
                          "--no-progress"]) == 0
    episodes = recording.read_episodes(tmp_path / "rec" / "frontier_uavs3.mcap")
    df = pd.read_csv(out)
    assert sorted(ep.episode_id for ep in episodes) == [0, 1, 2]
    for ep in episodes:
        row = df[df["episode"] == ep.episode_id].iloc[0]
        assert ep.metrics["returned"] == row["returned"] and ep.metrics["steps"] == row["steps"]


def test_cli_rtn_with_a_missing_checkpoint_is_a_clear_error(capsys, tmp_path):
    code, err = run_cli(capsys, "--policy", "rtn", "--checkpoint", str(tmp_path / "missing.pt"))
    assert code == 2 and "missing.pt" in err


def test_rtn_and_half_energy_with_a_checkpoint(tmp_path):
    """Through the registry: an (untrained) policy export of the RTN network, on short episodes."""
    import torch

    import agents.checkpoint as ckpt_mod
    from agents.network import QNetwork
    from suite.registry import make_policy
    torch.manual_seed(0)
    net = QNetwork("global_local+centering")
    path = tmp_path / "policy.pt"
    ckpt_mod.save_checkpoint(path, {
        "config": {"variant": "global_local+centering"}, "network": ckpt_mod.network_info(net),
        "counters": {"grad_steps": 0, "env_steps": 0, "transitions": 0, "episodes": 0},
        "weights_dtype": "fp32", "online": net.state_dict()}, ckpt_mod.POLICY_FORMAT)
    world = WorldConfig(energy_range=(6, 10), energy_norm=450)  # short episodes, the paper's energy scale
    for name in ("rtn", "half_energy_return"):
        policy = make_policy(name, checkpoint=path, device="cpu", world_config=world)
        df = evaluate(policy, uavs=(2,), episodes=2, world=world, progress=False)
        assert set(df["policy"]) == {name} and set(df["variant"]) == {"global_local+centering"}
        assert set(df["checkpoint_sha256"]) == {ckpt_mod.file_sha256(path)} and set(df["world"]) == {"custom"}


def test_summarize_a_csv_read_back(tmp_path):
    df = evaluate(RandomPolicy(0), uavs=(2, 3), episodes=4, progress=False)
    df.to_csv(tmp_path / "r.csv", index=False)
    again = summarize(pd.read_csv(tmp_path / "r.csv"))     # empty variant -> NaN must not drop rows
    assert again["episodes"].tolist() == [4, 4]
    np.testing.assert_allclose(again["return_rate"], summarize(df)["return_rate"])


def test_progress_counts_episode_steps_to_exactly_the_total_and_logs_lines(monkeypatch, capsys):
    """Every episode adds exactly max_steps to the bar (its steps, then the unused rest), so the bar
    ends at its total; off a terminal it prints whole lines (no carriage-return redraws)."""
    from benchmark.env import world_preset
    from benchmark.env.maps import sample_episodes
    from benchmark.evaluate import _progress_bar, max_steps

    class Count:
        n = 0

        def update(self, k=1):
            self.n += k

    config = world_preset("tight")
    bar = Count()
    run_episodes(RandomPolicy(0), sample_episodes(0, np.arange(5), config, (1, 1), num_uavs=3), config, bar=bar)
    assert bar.n == 5 * max_steps(config) == 5 * config.energy_range[1]
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    log = _progress_bar(100, "evaluate x", True)
    log.update(100)
    log.close()
    err = capsys.readouterr().err
    assert "evaluate x" in err and "100/100" in err and "\r" not in err


def test_uav_counts_share_batches_in_order():
    """Episodes 0..2 at 3 and at 5 UAVs in batches of 2: the second batch holds one of each count."""
    from benchmark.evaluate import _pooled_batches
    got = [[(n, ids.tolist()) for n, ids in batch] for batch in _pooled_batches((3, 5), 3, 2)]
    assert got == [[(3, [0, 1])], [(3, [2]), (5, [0])], [(5, [1, 2])]]
    assert [[(n, ids.tolist()) for n, ids in b] for b in _pooled_batches((2,), 2, 256)] == [[(2, [0, 1])]]
    # 10 per count: one batch of 64 and one of the rest; 64 per count: each count alone
    assert [sum(len(ids) for _, ids in b) for b in _pooled_batches((2, 3, 4, 5, 6), 10, 256)] == [50]
    assert [sum(len(ids) for _, ids in b) for b in _pooled_batches(range(2, 9), 10, 256)] == [64, 6]
    assert [[n for n, _ in b] for b in _pooled_batches((2, 3), 64, 100)] == [[2], [3]]
    assert [len(b[0][1]) for b in _pooled_batches((2,), 300, 256)] == [256, 44]


def test_episodes_concat_keeps_every_episode_in_order():
    from benchmark.env import WorldConfig, sample_episodes
    from benchmark.env.maps import Episodes
    cfg = WorldConfig()
    a, b = sample_episodes(4, [0, 1], cfg, num_uavs=2), sample_episodes(4, [1], cfg, num_uavs=5)
    both = Episodes.concat([a, b])
    assert len(both) == 3 and both.ids.tolist() == [0, 1, 1] and both.num_uavs.tolist() == [2, 2, 5]
    np.testing.assert_array_equal(both.obstacles[1], both.obstacles[2])
    np.testing.assert_array_equal(both.energies[2], b.energies[0])
    with pytest.raises(ValueError, match="at least one batch"):
        Episodes.concat([])
