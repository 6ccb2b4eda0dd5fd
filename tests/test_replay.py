"""benchmark.recording.replay: an MCAP episode converted to a Rerun .rrd that `rerun rrd verify` accepts.

No test opens a viewer: spawning is only checked through the command it would run.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmark.env import WorldConfig, reset, sample_episodes, step
from benchmark.env.metrics import episode_metrics
from benchmark.recording import (CELL_CLASSES, VIEWER_BIND, Recorder, cell_classes, main_replay, read_episodes,
                                 replay, viewer_command)

pytest.importorskip("rerun")

CFG = WorldConfig(energy_range=(30, 40))


def _rerun_cli():
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return exe if Path(exe).exists() else None


def _run_cli(*args):
    exe = _rerun_cli()
    if exe is None:
        pytest.skip("the rerun CLI (shipped in the rerun-sdk wheel) is not installed")
    # RERUN_APP_ONLY: no analytics opt-in banner; nothing is spawned.
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "RERUN_APP_ONLY": "true"})


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory):
    """Episodes 0..2 of stream 7 played one after another with random actions."""
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    rng = np.random.default_rng(7)
    with Recorder(path, {"seed": 7, "config": CFG}) as rec:
        for i in range(3):
            state = reset(sample_episodes(7, [i], CFG, num_uavs=3), CFG)
            rec.begin(state, [0])
            while not state.done[0]:
                new, res = step(state, rng.integers(0, 6, size=(1, 6)), CFG)
                rec.step(state, new, res, [0])
                state = new
            rec.end(state, [0], episode_metrics(state))
    return path


def test_replay_writes_an_rrd_that_rerun_verifies(mcap_file, tmp_path):
    rrd = tmp_path / "episode.rrd"
    ep = replay(mcap_file, rrd=rrd)
    assert ep.episode_id == 0 and rrd.stat().st_size > 0
    verify = _run_cli("rrd", "verify", str(rrd))
    assert verify.returncode == 0, verify.stdout + verify.stderr
    printed = _run_cli("rrd", "print", str(rrd))
    assert printed.returncode == 0, printed.stderr
    for entity in ("world/grid", "world/uavs", "world/trajectories", "plots/energy/uav0", "plots/energy/uav2",
                   "plots/exploration/exploration_rate", "events"):
        assert entity in printed.stdout, entity


def test_replay_cli_picks_an_episode_by_id(mcap_file, tmp_path, capsys):
    rrd = tmp_path / "two.rrd"
    assert main_replay([str(mcap_file), "--episode", "2", "--rrd", str(rrd)]) == 0
    assert "episode 2:" in capsys.readouterr().out and rrd.exists()
    assert main_replay([str(mcap_file), "--episode", "9", "--rrd", str(rrd)]) == 1
    assert "episode 9 is not in the recording" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main_replay([str(mcap_file)])   # neither --rrd nor --spawn


def test_python_m_benchmark_replay(mcap_file, tmp_path):
    rrd = tmp_path / "cli.rrd"
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "benchmark", "replay", str(mcap_file), "--rrd", str(rrd)],
                         cwd=root, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(root)})
    assert out.returncode == 0, out.stderr
    assert rrd.stat().st_size > 0


def test_replay_needs_an_output(mcap_file):
    with pytest.raises(ValueError, match="needs an output"):
        replay(mcap_file)


def test_spawned_viewer_binds_localhost_only():
    cmd = viewer_command(9999, executable="rerun")
    assert VIEWER_BIND == "127.0.0.1"
    assert cmd[:5] == ["rerun", "--bind", "127.0.0.1", "--port", "9999"]


def test_cell_classes_of_the_legend(mcap_file):
    ep = read_episodes(mcap_file)[0]
    classes = cell_classes(ep.obstacles, ep.landing, ep.explored)
    assert {c for c, *_ in CELL_CLASSES} >= set(np.unique(classes).tolist())
    assert (classes[ep.landing] == 3).all()
    assert (classes[ep.explored & ep.obstacles & ~ep.landing] == 2).all()
    assert (classes[~ep.explored & ~ep.obstacles & ~ep.landing] == 0).all()


def test_rerun_reads_the_mcap_file_with_its_own_mcap_implementation(mcap_file):
    """A second MCAP implementation (Rust, inside the rerun CLI) parses the recording and its schemas."""
    info = _run_cli("mcap", "info", str(mcap_file))
    assert info.returncode == 0, info.stderr
    for name in ("uavbench.RunMetadata/v1", "uavbench.EpisodeMap/v1", "uavbench.EpisodeStep/v1",
                 "uavbench.EpisodeSummary/v1"):
        assert name in info.stdout
