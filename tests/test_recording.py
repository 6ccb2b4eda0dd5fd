"""benchmark.recording: MCAP recording, reading and validation, metrics from the file, determinism,
size, recovery of a recording whose writer was killed (SIGKILL)."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmark.env import WorldConfig, reset, sample_episodes, step
from benchmark.env.metrics import episode_metrics
from benchmark.env.state import put_states
from benchmark.recording import (SCHEMA_NAMES, TOOL, TOPICS, Recorder, decode_mask, encode_mask, log_time,
                                 main_recover, read_episodes, read_run, reconstruct_metrics, recover)

ROOT = Path(__file__).resolve().parents[1]
SHORT = WorldConfig(energy_range=(30, 40))   # episodes of <= 40 steps


def drive(rec, seed, num_episodes, num_envs=3, config=SHORT, num_uavs=None, actions=6):
    """Play episodes 0..num_episodes-1 of stream `seed` on `num_envs` envs with random actions (from
    default_rng(seed)), refilling finished envs; returns {episode id: (final metrics, final state)}."""
    rng = np.random.default_rng(seed)
    e = min(num_envs, num_episodes)
    state = reset(sample_episodes(seed, np.arange(e), config, num_uavs=num_uavs), config)
    rec.begin(state, np.arange(e))
    nxt, running, out = e, np.ones(e, dtype=bool), {}
    while running.any():
        new, res = step(state, rng.integers(0, actions, size=(e, config.max_uavs)), config)
        rec.step(state, new, res, np.flatnonzero(running))
        done = np.flatnonzero(running & res.done)
        if len(done):
            final = new.take(done)
            metrics = episode_metrics(final)
            rec.end(new, done, metrics)
            for j in range(len(done)):
                out[int(final.episode_id[j])] = ({k: v[j] for k, v in metrics.items()}, final.take([j]))
            refill = done[:max(0, min(len(done), num_episodes - nxt))]
            if len(refill):
                fresh = reset(sample_episodes(seed, np.arange(nxt, nxt + len(refill)), config, num_uavs=num_uavs),
                              config)
                nxt += len(refill)
                new = put_states(new, refill, fresh)
                rec.begin(new, refill)
            running[done[len(refill):]] = False
        state = new
    return out


def record(path, seed=1, num_episodes=7, **kwargs):
    writer_kwargs = {k: kwargs.pop(k) for k in ("compression", "chunk_size", "writer") if k in kwargs}
    with Recorder(path, {"seed": seed, "config": kwargs.get("config", SHORT), "policy": {"name": "random"}},
                  **writer_kwargs) as rec:
        return drive(rec, seed, num_episodes, **kwargs)


def same(a, b) -> bool:
    return (a == b) or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    finals = record(path, seed=1, num_episodes=7)
    return path, finals


# ------------------------------------------------------------------------------------ round trip
def test_every_episode_read_back_with_its_map_steps_and_summary(recorded):
    path, finals = recorded
    episodes = read_episodes(path)
    assert sorted(ep.episode_id for ep in episodes) == sorted(finals) == list(range(7))
    truth = sample_episodes(1, np.arange(7), SHORT)
    for ep in episodes:
        assert ep.complete and ep.run["tool"] == TOOL
        i = ep.episode_id
        np.testing.assert_array_equal(ep.obstacles, truth.obstacles[i])
        np.testing.assert_array_equal(ep.landing, truth.landing[i])
        assert ep.num_uavs == truth.num_uavs[i]
        assert [s["t"] for s in ep.steps] == list(range(1, len(ep.steps) + 1))
        final_state = finals[i][1]
        assert ep.summary["t"] == len(ep.steps) == int(final_state.t[0])
        np.testing.assert_array_equal(ep.explorable, final_state.explorable[0])
        # Revealed cells accumulate to the final explored map.
        *_, explored = ep.explored_maps()
        np.testing.assert_array_equal(explored, final_state.explored[0])
        n = ep.num_uavs
        np.testing.assert_array_equal(ep.positions()[-1], final_state.position[0, :n])
        np.testing.assert_array_equal(ep.energies()[-1], final_state.energy[0, :n])


def test_metrics_reconstructed_from_the_file_equal_the_summary_and_the_core(recorded):
    path, finals = recorded
    for ep in read_episodes(path):
        rebuilt = reconstruct_metrics(ep)
        core = finals[ep.episode_id][0]
        assert set(rebuilt) == set(core) == set(ep.metrics)
        for name, value in rebuilt.items():
            assert same(value, float(core[name]) if isinstance(value, float) else int(core[name])), name
            assert same(value, ep.metrics[name]), name


def test_step_message_holds_what_the_step_did(tmp_path):
    cfg = SHORT
    state = reset(sample_episodes(4, [0, 1], cfg, num_uavs=3), cfg)
    actions = np.array([[1, 5, 2, 0, 0, 0], [3, 4, 5, 0, 0, 0]])
    new, res = step(state, actions, cfg)
    with Recorder(tmp_path / "one.mcap", {}) as rec:
        rec.begin(state, [0, 1])
        rec.step(state, new, res, [0, 1])
        new = new.replace(active=np.zeros_like(new.active))   # pretend both ended, to close the episodes
        rec.end(new, [0, 1])
    episodes = read_episodes(tmp_path / "one.mcap")
    assert [ep.episode_id for ep in episodes] == [0, 1]
    for e, ep in enumerate(episodes):
        (msg,) = ep.steps
        assert msg["t"] == 1 and msg["env"] == e
        assert msg["position"] == new.position[e, :3].tolist()
        assert msg["energy"] == new.energy[e, :3].tolist()
        assert msg["proposed"] == actions[e, :3].tolist()
        assert msg["applied"] == res.applied[e, :3].tolist()
        assert msg["replaced"] == res.replaced[e, :3].tolist()
        assert msg["acted"] == [True] * 3
        for name in ("explore", "safety", "landing_failure", "energy"):
            assert msg["terms"][name] == res.terms[name][e, :3].tolist()
        assert msg["revealed"] == np.flatnonzero(new.explored[e] & ~state.explored[e]).tolist()
        assert ep.summary["metrics"]["launched"] == 3


def test_vector_env_with_auto_reset(tmp_path):
    from benchmark.env import VectorEnv
    env = VectorEnv(3, SHORT, seed=9)
    rng = np.random.default_rng(9)
    ended = {}
    with Recorder(tmp_path / "vec.mcap", {"seed": 9}) as rec:
        state = env.reset()
        rec.begin(state, np.arange(3))
        while len(ended) < 6:
            prev = state
            state, result, finished = env.step(rng.integers(0, 6, size=(3, 6)))
            rec.step(prev, state, result, np.arange(3), finished=finished)
            if finished is not None:
                rec.end(finished.state, finished.envs, finished.metrics)
                for j, eid in enumerate(finished.episode_ids.tolist()):
                    ended[eid] = {k: v[j] for k, v in finished.metrics.items()}
                rec.begin(state, finished.envs)
    episodes = read_episodes(tmp_path / "vec.mcap")
    assert sorted(ep.episode_id for ep in episodes) == sorted(ended)
    for ep in episodes:
        for name, value in reconstruct_metrics(ep).items():
            assert same(value, ended[ep.episode_id][name].item()), name
    assert len(read_episodes(tmp_path / "vec.mcap", complete_only=False)) == len(ended) + 3


def test_inactive_uavs_have_null_actions(recorded):
    path, _ = recorded
    for ep in read_episodes(path):
        for s in ep.steps:
            for i, acted in enumerate(s["acted"]):
                assert (s["proposed"][i] is None) == (not acted) == (s["applied"][i] is None)
                assert s["status"][i] in ("active", "returned", "crashed")


def test_run_metadata_and_schemas(recorded):
    path, _ = recorded
    run = read_run(path)
    assert run["tool"] == TOOL and run["schema_version"] == 1
    assert run["metadata"]["seed"] == 1
    assert run["metadata"]["config"]["energy_range"] == [30, 40]
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names == SCHEMA_NAMES
    for schema in summary.schemas.values():
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["title"] == schema.name
    assert all(c.message_encoding == "json" for c in summary.channels.values())


def test_mask_encoding_round_trip():
    rng = np.random.default_rng(0)
    for m in (3, 7, 32):
        mask = rng.random((m, m)) < 0.3
        np.testing.assert_array_equal(decode_mask(encode_mask(mask), m), mask)


# ------------------------------------------------------------------------------------ the file is MCAP
def test_reference_mcap_readers_open_the_file(recorded):
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    path, _ = recorded
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=False))
    assert summary.statistics.message_count == len(messages)
    times = [m.log_time for _, _, m in messages]
    assert summary.statistics.message_start_time == min(times)
    assert summary.statistics.message_end_time == max(times)
    counts = {}
    for _, channel, _ in messages:
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts[TOPICS[0]] == 1 and counts["/episode/map"] == counts["/episode/summary"] == 7
    with open(path, "rb") as f:   # every chunk's CRC and the summary's
        records = list(StreamReader(f, validate_crcs=True).records)
    assert sum(type(r).__name__ == "Message" for r in records) == len(messages)
    # log times: a pure function of (episode id, t), summary after the last step
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            data = json.loads(message.data)
            if channel.topic == "/episode/step":
                assert message.log_time == log_time(data["episode_id"], data["t"])
            elif channel.topic == "/episode/summary":
                assert message.log_time == log_time(data["episode_id"], data["t"], 1)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_lean_writer_matches_the_reference_mcap_writer_byte_for_byte(tmp_path, compression):
    a, b = tmp_path / "fast.mcap", tmp_path / "mcap.mcap"
    record(a, seed=2, num_episodes=4, compression=compression, chunk_size=4096, writer="fast")
    record(b, seed=2, num_episodes=4, compression=compression, chunk_size=4096, writer="mcap")
    assert a.read_bytes() == b.read_bytes()


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    record(tmp_path / "a.mcap", seed=5, num_episodes=5)
    record(tmp_path / "b.mcap", seed=5, num_episodes=5)
    record(tmp_path / "c.mcap", seed=6, num_episodes=5)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    assert (tmp_path / "a.mcap").read_bytes() != (tmp_path / "c.mcap").read_bytes()


def test_a_450_step_4_uav_episode_takes_at_most_100_kb(tmp_path):
    cfg = WorldConfig(energy_range=(450, 450))
    path = tmp_path / "long.mcap"
    finals = record(path, seed=3, num_episodes=1, num_envs=1, config=cfg, num_uavs=4, actions=5)  # never land
    (ep,) = read_episodes(path)
    assert len(ep.steps) == 450 and ep.num_uavs == 4 and finals[0][0]["crashed"] == 4
    size = path.stat().st_size
    print(f"450-step 4-UAV episode: {size} bytes")
    assert size <= 100_000


# ------------------------------------------------------------------------------------ validation
def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello, this is not MCAP\n")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_episodes(bad)
    with pytest.raises(ValueError, match="not an MCAP file"):
        recover(bad, tmp_path / "fixed.mcap")


def _foreign_mcap(path, schema_name, topic="/run", payload=b"{}"):
    from mcap.writer import Writer
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(library="some other tool")
        sid = w.register_schema(schema_name, "jsonschema", b"{}")
        cid = w.register_channel(topic, "json", sid)
        w.add_message(cid, 0, payload, 0)
        w.finish()


def test_mcap_from_another_tool(tmp_path):
    other = tmp_path / "other.mcap"
    _foreign_mcap(other, "robot.Pose", topic="/pose")
    with pytest.raises(ValueError, match=f"not a {TOOL} recording.*/pose.*some other tool"):
        read_episodes(other)


def test_mcap_of_another_schema_version(tmp_path):
    newer = tmp_path / "v2.mcap"
    _foreign_mcap(newer, f"{TOOL}.RunMetadata/v2")
    with pytest.raises(ValueError, match="schema version mismatch.*RunMetadata/v2.*RunMetadata/v1"):
        read_episodes(newer)


def test_run_message_of_another_tool_or_version(tmp_path, recorded):
    from mcap.writer import Writer
    path, _ = recorded
    for field, value, pattern in (("tool", "elsewhere", "names tool 'elsewhere'"),
                                  ("schema_version", 2, "schema version mismatch")):
        out = tmp_path / f"{field}.mcap"
        with open(out, "wb") as f:
            w = Writer(f)
            w.start(library="forged")
            ids = {}
            for topic in TOPICS:
                sid = w.register_schema(SCHEMA_NAMES[topic], "jsonschema", b"{}")
                ids[topic] = w.register_channel(topic, "json", sid)
            w.add_message(ids["/run"], 0, json.dumps({"tool": TOOL, "schema_version": 1, "metadata": {},
                                                      field: value}).encode(), 0)
            w.finish()
        with pytest.raises(ValueError, match=pattern):
            read_episodes(out)


def test_truncated_file_is_reported_with_the_way_out(tmp_path, recorded):
    path, _ = recorded
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(ValueError, match="truncated.*recover"):
        read_episodes(cut)
    cut.write_bytes(data[:-100])   # only the summary section lost: every message is still there
    assert len(read_episodes(cut)) == 7


def test_hook_misuse_is_refused(tmp_path):
    cfg = SHORT
    state = reset(sample_episodes(0, [0, 1], cfg), cfg)
    new, res = step(state, np.zeros((2, 6), dtype=np.int64), cfg)
    with Recorder(tmp_path / "x.mcap", {}) as rec:
        with pytest.raises(ValueError, match="no episode in progress"):
            rec.step(state, new, res, [0])
        rec.begin(state, [0])
        with pytest.raises(ValueError, match="still has episode 0"):
            rec.begin(state, [0])
        with pytest.raises(ValueError, match="env 1 has no episode in progress"):
            rec.step(state, new, res, [0, 1])
        other = reset(sample_episodes(0, [5, 6], cfg), cfg)
        with pytest.raises(ValueError, match="env 0 holds episode 5, but the recorder has 0"):
            rec.step(other, new, res, [0])
        with pytest.raises(ValueError, match="auto-reset"):
            rec.step(state, other, res, [0])
        with pytest.raises(ValueError, match="shape"):
            rec.end(new, [0], {"steps": np.zeros(3)})
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "y.mcap", {}, compression="gzip")


def test_metadata_must_be_json_able(tmp_path):
    with pytest.raises(TypeError, match="not JSON-able"):
        Recorder(tmp_path / "z.mcap", {"thing": object()})


def test_module_imports_without_mcap_or_rerun():
    code = ("import sys, benchmark.recording, benchmark.env; "
            "assert 'mcap' not in sys.modules and 'rerun' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})


# ------------------------------------------------------------------------------------ recovery
CHILD = r"""
import sys, time
import numpy as np
from benchmark.env import WorldConfig, reset, sample_episodes, step
from benchmark.env.metrics import episode_metrics
from benchmark.recording import Recorder

cfg = WorldConfig(energy_range=(30, 40))
rng = np.random.default_rng(0)
deadline = time.monotonic() + 60          # never outlive a failed test
rec = Recorder(sys.argv[1], {"seed": 0, "config": cfg}, chunk_size=2048)
for i in range(10 ** 6):
    state = reset(sample_episodes(0, [i], cfg), cfg)
    rec.begin(state, [0])
    while not state.done[0]:
        new, res = step(state, rng.integers(0, 6, size=(1, 6)), cfg)
        rec.step(state, new, res, [0])
        state = new
    rec.end(state, [0], episode_metrics(state))
    print(i, flush=True)
    if time.monotonic() > deadline:
        break
    time.sleep(0.01)                       # let the parent's SIGKILL land while the loop runs
"""


def test_recover_salvages_the_episodes_of_a_killed_recorder(tmp_path):
    broken, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(broken)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        ended = -1
        while ended < 2:   # episodes 0, 1, 2 finished and flushed
            line = proc.stdout.readline()
            assert line, f"recorder subprocess exited early (code {proc.poll()})"
            ended = int(line)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(ValueError, match="truncated"):
        read_episodes(broken)
    n = recover(broken, fixed)
    assert n >= 3
    episodes = read_episodes(fixed)
    assert [ep.episode_id for ep in episodes] == list(range(n))
    for ep in episodes:
        assert ep.complete
        assert all(same(v, ep.metrics[k]) for k, v in reconstruct_metrics(ep).items())
    from mcap.reader import make_reader
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(list(reader.iter_messages()))


def _summaries_per_chunk(path):
    """[(end offset of the chunk record, summary messages in it)] in file order."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    import io
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    summary_channel = next(c.id for c in summary.channels.values() if c.topic == "/episode/summary")
    out = []
    for index in summary.chunk_indexes:
        start = index.chunk_start_offset
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[start + 9:start + index.chunk_length])))
        n = sum(isinstance(r, Message) and r.channel_id == summary_channel for r in breakup_chunk(chunk))
        out.append((start + index.chunk_length, n))
    return out


def test_recover_at_every_kind_of_break(tmp_path):
    """Cut a finished recording anywhere (and append a torn record): recover keeps exactly the episodes
    whose summary lies in a chunk wholly before the break."""
    path = tmp_path / "whole.mcap"
    record(path, seed=3, num_episodes=6, chunk_size=3000)
    data = path.read_bytes()
    chunks = _summaries_per_chunk(path)
    assert len(chunks) > 6 and sum(n for _, n in chunks) == 6
    rng = np.random.default_rng(0)
    cuts = {end for end, _ in chunks} | {end - 1 for end, _ in chunks} | set(rng.integers(60, len(data), 8).tolist())
    for cut in sorted(cuts):
        broken = tmp_path / "broken.mcap"
        broken.write_bytes(data[:cut] + (b"\x06\x40\x00torn" if cut % 2 else b""))
        expected = sum(n for end, n in chunks if end <= cut)
        if cut < chunks[0][0]:   # the first chunk holds the schemas and channels
            with pytest.raises(ValueError, match="nothing to salvage"):
                recover(broken, tmp_path / "fixed.mcap")
            continue
        assert recover(broken, tmp_path / "fixed.mcap") == expected, cut
        assert len(read_episodes(tmp_path / "fixed.mcap")) == expected
        assert recover(broken, tmp_path / "partial.mcap", keep_partial=True) == expected
        partial = read_episodes(tmp_path / "partial.mcap", complete_only=False)
        assert sum(ep.complete for ep in partial) == expected


def test_recover_cli(tmp_path, recorded, capsys):
    path, _ = recorded
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[:-50])
    assert main_recover([str(cut), str(tmp_path / "ok.mcap")]) == 0
    assert "7 complete episodes" in capsys.readouterr().out
    assert len(read_episodes(tmp_path / "ok.mcap")) == 7
    assert main_recover([str(tmp_path / "missing.mcap"), str(tmp_path / "x.mcap")]) == 1
