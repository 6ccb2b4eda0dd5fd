"""suite.bench: docs/speed.md's tables are generated from results/bench/*.json and are current; a
saved bench file is named by its date and commit and records its machine."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from suite import bench

ROOT = Path(__file__).resolve().parents[1]

FAKE = {
    "machine": {"cpu": "Some CPU", "cores": 2, "torch_threads": 2, "precision": "fp32",
                "kernels": {"portable": False, "fused_fp32": True, "fused_bf16": False, "cpu_flags": ["avx2", "fma"]}},
    "date": "2026-12-18T09:30:00Z", "git": {"commit": "abcdef1" + "0" * 33, "dirty": True},
    "env_agent_steps_per_s": 1234567.8, "precision_chosen": "fp32", "train_config": {"mode": "fp32_eager"},
    "train_steps_per_s": 45.678, "train_steps_per_s_by_mode": {"fp32_eager": 45.678, "fp32_eager_2_threads": 60.01},
    "train_steps_per_s_by_variant": {"none": 20.0, "global_local": 80.04, "centering": 4.567},
    "record_overhead_percent": 12.34,
}
AB = {"rev": "HEAD", "rev_commit": "7654321" + "0" * 33, "working_tree_commit": "1111111" + "0" * 33,
      "working_tree_dirty": False, "threads": 1, "rounds": 3,
      "train": {"working_tree": {"median": 50.04}, "rev": {"median": 40.0}, "median_ratio": 1.2512},
      "collect": {"working_tree": {"median": 10000.4}, "rev": {"median": 9000.0}, "median_ratio": 1.111}}


def _doc(path: Path) -> Path:
    path.write_text("# Speed\n\nprose\n\n<!-- bench-table:begin: generated -->\nstale\n<!-- bench-table:end -->\n"
                    "\nafter\n")
    return path


def test_the_speed_doc_tables_are_current():
    if not bench.git_history(ROOT):
        pytest.skip("'committed in' needs the repository's full git history")
    path, current = bench.write_table(check=True)
    assert current, f"{path}'s bench tables are stale: run `python -m benchmark bench table`"


def test_fake_bench_files_give_known_rows(tmp_path):
    files = tmp_path / "bench"
    files.mkdir()
    (files / "bench-2026-12-18-abcdef1.json").write_text(json.dumps(FAKE))
    (files / "bench-2026-12-01-1234567-old.json").write_text(json.dumps({"env_agent_steps_per_s": 1000.0}))
    (files / "ab-2026-12-02-7654321.json").write_text(json.dumps(AB))
    doc = _doc(tmp_path / "speed.md")
    assert bench.write_table(doc, files) == (doc, False)
    text = doc.read_text()
    new = ("| `results/bench/bench-2026-12-18-abcdef1.json` | abcdef1, dirty | Some CPU (avx2, fma) | fused fp32; fp32 "
           "| 1,234,568 | 45.7; 60.0 | –; 45.7 | 20.0 / 80.0 / 4.57 | – | – | 12.3 % | – |")
    old = "| `results/bench/bench-2026-12-01-1234567-old.json` | 1234567 | – | – | 1,000 |" + " – |" * 7
    assert new in text and old in text and text.index(old) < text.index(new)  # in the order they were made
    assert ("| `results/bench/ab-2026-12-02-7654321.json` | 1111111 | 7654321 | 1 | 3 | 50.0 vs 40.0 (1.25) "
            "| 10,000 vs 9,000 (1.11) |") in text
    assert "stale" not in text and text.startswith("# Speed\n\nprose\n\n<!-- bench-table:begin") and text.endswith(
        "<!-- bench-table:end -->\n\nafter\n")
    assert bench.write_table(doc, files, check=True) == (doc, True)
    doc.write_text("no markers\n")
    with pytest.raises(ValueError, match="bench-table:begin"):
        bench.write_table(doc, files)


def test_the_table_command_writes_and_checks(tmp_path, capsys):
    doc = _doc(tmp_path / "speed.md")
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "ab-2026-12-02-7654321.json").write_text(json.dumps(AB))
    args = ["table", "--doc", str(doc), "--bench-dir", str(tmp_path / "bench")]
    assert bench.main([*args, "--check"]) == 1 and "stale" in capsys.readouterr().out
    assert bench.main(args) == 0
    assert bench.main([*args, "--check"]) == 0 and "current" in capsys.readouterr().out


def test_save_names_the_file_by_date_and_commit_and_needs_the_machine(tmp_path):
    path = bench.save(FAKE, "env-eval", tmp_path)
    assert path.name == "bench-2026-12-18-abcdef1-env-eval.json" and json.loads(path.read_text()) == FAKE
    with pytest.raises(FileExistsError, match="exists"):
        bench.save(FAKE, "env-eval", tmp_path)
    assert bench.save(FAKE, bench_dir=tmp_path).name == "bench-2026-12-18-abcdef1.json"
    with pytest.raises(ValueError, match="suffix='Env eval'"):
        bench.save(FAKE, "Env eval", tmp_path)
    no_threads = {**FAKE, "machine": {k: v for k, v in FAKE["machine"].items() if k != "torch_threads"}}
    with pytest.raises(ValueError, match="torch_threads"):
        bench.save(no_threads, "x", tmp_path)
    with pytest.raises(ValueError, match="git.commit"):
        bench.save({**FAKE, "git": {"commit": None, "dirty": None}}, "y", tmp_path)


def test_the_bench_output_records_what_a_saved_file_needs(capsys):
    m = bench.machine()
    assert set(bench.SAVED_MACHINE_KEYS) <= set(m) and m["precision"] in ("fp32", "bf16") and m["torch_threads"] >= 1
    p = bench.provenance()
    assert p["date"].endswith("Z") and (p["git"]["commit"] is None or len(p["git"]["commit"]) == 40)
    with pytest.raises(SystemExit):
        bench.main(["--quick", "--save"])  # refused before anything runs
    assert "--save: not with --quick" in capsys.readouterr().err
