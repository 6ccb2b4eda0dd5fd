"""paper_figures.results_index: results/README.md is generated from results/ and is current."""
from __future__ import annotations

import json
from pathlib import Path

from paper_figures import results_index

ROOT = Path(__file__).resolve().parents[1]


def test_a_published_agent_row_reads_its_run_record(tmp_path):
    run = tmp_path / "checkpoints" / "table2" / "x"
    run.mkdir(parents=True)
    (run / "agent.pt").write_bytes(b"")
    (run / "run.json").write_text(json.dumps({
        "train": {"preset": "cpu", "variant": "none", "penalty": "constant", "difficulty": [2, 1], "seed": 3},
        "environment": {"precision": "fp32", "kernels": {"cpu_flags": ["avx2", "fma"]}},
        "resumes": [{"git": {"commit": "bbbbbbbbbb"}}, {"git": {"commit": "aaaaaaaaaa"}}]}))
    (run / "git.json").write_text(json.dumps({"commit": "aaaaaaaaaa"}))
    (run / "metrics.csv").write_text("grad_step,wall_s\n1000,10\n20000,7200\n")
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "bench-x.json").write_text(json.dumps({"machine": {"cpu": "Some CPU"}}))
    text = results_index.render(tmp_path)
    assert ("| `checkpoints/table2/x` | cpu | none | constant | [2,1] | 3 | 20,000 | 2.00 | fp32 | avx2, fma "
            "| aaaaaaa bbbbbbb |") in text
    assert "| `bench-x.json` | Some CPU |" in text and "`checkpoints`:" in text and "`fig3`" not in text
    (run / "published.json").write_text(json.dumps({"checkpoint": "ckpt_000001000.pt", "grad_step": 1000}))
    assert "| `checkpoints/table2/x` | cpu | none | constant | [2,1] | 3 | 1,000 | 0.00 |" in results_index.render(tmp_path)
    (run / "published.json").unlink()  # a run record that went on past its published checkpoint
    path, current = results_index.write(tmp_path)
    assert not current and path.read_text() == text
    assert results_index.write(tmp_path, check=True) == (path, True)


def test_a_run_resumed_on_another_machine_lists_each_machine(tmp_path):
    """A resume records the machine of the steps before it (`environment_before`): the row names both."""
    run = tmp_path / "checkpoints" / "x"
    run.mkdir(parents=True)
    (run / "agent.pt").write_bytes(b"")
    avx2 = {"precision": "fp32", "kernels": {"cpu_flags": ["avx2", "fma"]}}
    wide = {"precision": "bf16", "kernels": {"cpu_flags": ["avx2", "fma", "avx512_bf16"]}}
    (run / "run.json").write_text(json.dumps({"train": {"preset": "cpu"}, "environment": wide, "resumes": [
        {"git": {"commit": "aaaaaaaaaa"}, "environment_before": avx2},
        {"git": {"commit": "aaaaaaaaaa"}, "environment_before": wide}]}))
    (run / "metrics.csv").write_text("grad_step,wall_s\n1000,10\n")
    assert "| fp32 then bf16 | avx2, fma then avx2, fma, avx512_bf16 |" in results_index.render(tmp_path)
    record = json.loads((run / "run.json").read_text())  # back on the first machine: named again
    (run / "run.json").write_text(json.dumps({**record, "environment": avx2}))
    assert "| fp32 then bf16 then fp32 |" in results_index.render(tmp_path)


def test_the_committed_results_readme_is_current():
    path, current = results_index.write(ROOT / "results", check=True)
    assert current, f"{path} is stale: run `python -m paper_figures results-index`"


def test_the_command_writes_and_checks(tmp_path, capsys):
    from paper_figures.__main__ import main

    (tmp_path / "paper").mkdir()
    assert main(["results-index", "--results", str(tmp_path), "--check"]) == 1
    assert main(["results-index", "--results", str(tmp_path)]) == 0
    assert main(["results-index", "--results", str(tmp_path), "--check"]) == 0
    assert "current" in capsys.readouterr().out
