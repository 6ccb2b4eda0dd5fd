"""README.md's generated regions (paper_figures/readme.py): current with the committed results, and a
hand-built summary giving known rows."""
from __future__ import annotations

import pandas as pd
import pytest

from paper_figures.__main__ import main
from paper_figures.experiments import REPO
from paper_figures.readme import ReadmeError, table2_region, update_region


def test_the_readme_regions_are_current(capsys):
    assert main(["readme", "--check", "--results", str(REPO / "results")]) == 0, capsys.readouterr().out


def _row(entry, policy, metric, uavs, value, lo=None, hi=None, paper=None, steps=None):
    return {"experiment": "table2", "entry": entry, "policy": policy, "uavs": uavs, "metric": metric,
            "value": value, "ci_lo": lo, "ci_hi": hi, "paper_value": paper, "gradient_steps": steps}


def test_table2_region_from_a_hand_built_summary(tmp_path):
    rows = []
    for n in (2, 3, 4, 5, 6):
        for entry in ("global_local+centering", "global_local+centering@softmax0.1"):
            rows.append(_row(entry, "rtn", "exploration_rate", n, 90.0 + n, 89.0, 91.0 + n, 95.0, 200000))
            rows.append(_row(entry, "rtn", "return_rate", n, 80.0, 70.0, 85.5, 93.25, 200000))
        rows.append(_row("frontier", "frontier", "exploration_rate", n, 100.0))
        rows.append(_row("frontier", "frontier", "return_rate", n, 99.5))
    (tmp_path / "table2").mkdir()
    pd.DataFrame(rows).to_csv(tmp_path / "table2" / "summary.csv", index=False)
    text = table2_region(tmp_path)
    lines = text.splitlines()
    assert lines[2] == ("| RTN-Explorer exploration, greedy | 92.00 [89.00, 93.00] | 93.00 [89.00, 94.00] | "
                        "94.00 [89.00, 95.00] | 95.00 [89.00, 96.00] | 96.00 [89.00, 97.00] |")
    assert "| RTN-Explorer return, paper | 93.25 | 93.25 | 93.25 | 93.25 | 93.25 |" in lines
    assert lines[-1] == "| `frontier` baseline: exploration / return" + " | 100.00 / 99.50" * 5 + " |"
    assert not any("none" in line for line in lines)  # entries the summary lacks get no row
    # where the summary names the training presets, the rows do
    with_preset = pd.DataFrame(rows + [_row("none", "rtn", m, n, 50.0, steps=220000)
                                       for m in ("exploration_rate", "return_rate") for n in (2, 3, 4, 5, 6)])
    with_preset["preset"] = ["cpu_anneal" if e == "none" else "cpu" if e != "frontier" else "baseline"
                             for e in with_preset.entry]
    with_preset.to_csv(tmp_path / "table2" / "summary.csv", index=False)
    named = table2_region(tmp_path).splitlines()
    assert named[2].startswith("| RTN-Explorer (`cpu`) exploration, greedy | 92.00 [89.00, 93.00] |")
    assert "| `none` (`cpu_anneal`, 220k steps), greedy: exploration / return" + " | 50.00 / 50.00" * 5 + " |" in named
    pd.DataFrame(rows).to_csv(tmp_path / "table2" / "summary.csv", index=False)
    readme = tmp_path / "README.md"
    readme.write_text("a\n<!-- table2:begin -->\nold\n<!-- table2:end -->\nb\n")
    assert update_region(readme, "table2", text, check=True)[1] is False
    assert update_region(readme, "table2", text)[1] is False and update_region(readme, "table2", text)[1] is True
    assert readme.read_text() == f"a\n<!-- table2:begin -->\n{text}<!-- table2:end -->\nb\n"
    readme.write_text("no markers\n")
    with pytest.raises(ReadmeError, match="needs one <!-- table2:begin --> line"):
        update_region(readme, "table2", text)


def test_headline_region_from_a_hand_built_sweep(tmp_path):
    from paper_figures.readme import HEADLINE, headline_region

    from suite.sweep import _summaries

    rows, table2 = [], []
    for n in (2, 3):
        for seed, (e, r) in enumerate(((0.97, 90), (0.98, 95), (0.99, 100))):
            for sel in ("greedy", "softmax:0.1"):  # one episode per seed, 100 UAVs launched in it
                rows.append({"variant": "global_local+centering", "action_selection": sel, "penalty": "shortest_path",
                             "difficulty": "1,1", "uavs": n, "preset": "cpu_anneal", "world": "paper",
                             "gradient_steps": 220000, "cell": f"s{seed}", "train_seed": seed, "episode": 0,
                             "exploration_rate": e, "returned": r if sel == "greedy" else 100, "launched": 100,
                             "crashed": 0})
        for metric, paper in (("exploration_rate", 92.5), ("return_rate", 93.1)):
            table2.append(_row("global_local+centering", "rtn", metric, n, 0.0, paper=paper))
    (tmp_path / HEADLINE).mkdir()
    _, summary = _summaries(pd.DataFrame(rows), {})  # the sweep's own across-seed summary, as make headline copies it
    summary.to_csv(tmp_path / HEADLINE / "summary.csv", index=False)
    (tmp_path / "table2").mkdir()
    pd.DataFrame(table2).to_csv(tmp_path / "table2" / "summary.csv", index=False)
    lines = headline_region(tmp_path).splitlines()
    # three seeds 97, 98, 99: mean 98.0, sd 1.0, t(0.975, 2) = 4.303 -> half-width 2.5
    assert lines[2] == "| exploration %, greedy | 98.0 ± 2.5 | 98.0 ± 2.5 |"
    assert lines[4] == "| exploration %, paper | 92.5 | 92.5 |"
    assert lines[5] == "| return %, greedy | 95.0 ± 12.4 | 95.0 ± 12.4 |"
    assert lines[6] == "| return %, Eq. 28 (β = 0.1) | 100.0 ± 0.0 | 100.0 ± 0.0 |"
    assert not any("loops" in line for line in lines)  # no failure tables: no loop row
    for seed, loops in enumerate((0, 1, 2)):
        folder = tmp_path / HEADLINE / "failures" / f"s{seed}"
        folder.mkdir(parents=True)
        pd.DataFrame([{"action_selection": "greedy", "uavs": n, "launched": 100 * n, "loop": loops * n}
                      for n in (2, 3)]).to_csv(folder / "table.csv", index=False)
    assert headline_region(tmp_path).splitlines()[-1] == "| greedy loops, % of UAVs | 1.0 | 1.0 |"


def test_the_scratch_headline_is_its_own_region_from_its_own_folder(tmp_path):
    """`headline_scratch` reads results/cpu_anneal_scratch/ and names the make command that fills it; a
    name that is no headline region is refused with the allowed ones."""
    from paper_figures.readme import HEADLINES, ReadmeError, has_region, headline_region, update_headline

    assert HEADLINES == {"headline": "cpu_anneal", "headline_scratch": "cpu_anneal_scratch",
                         "headline_cpu_al": "cpu_al_scratch"}
    with pytest.raises(ReadmeError, match="run `make headline HEADLINE_PRESET=cpu_al HEADLINE_FROM=scratch`"):
        headline_region(tmp_path, HEADLINES["headline_cpu_al"])
    with pytest.raises(ReadmeError, match="cpu_anneal_scratch/summary.csv.*make headline HEADLINE_FROM=scratch"):
        headline_region(tmp_path, HEADLINES["headline_scratch"])
    readme = tmp_path / "README.md"
    readme.write_text("x\n<!-- headline:begin -->\n<!-- headline:end -->\n")
    assert has_region(readme, "headline") and not has_region(readme, "headline_scratch")
    assert not has_region(tmp_path / "absent.md", "headline")
    with pytest.raises(ReadmeError, match="allowed values: headline, headline_scratch, headline_cpu_al"):
        update_headline(tmp_path, readme, name="scratch")


def test_a_headline_region_is_kept_where_a_page_shows_it(tmp_path):
    """The other headlines' regions are rewritten in README.md or in their own results folder's
    README.md, wherever their markers are; a region no page holds is left out."""
    from paper_figures.readme import HEADLINES, README_HEADLINE, headline_pages

    readme, results = tmp_path / "README.md", tmp_path / "results"
    readme.write_text(f"<!-- {README_HEADLINE}:begin -->\n<!-- {README_HEADLINE}:end -->\n")
    assert README_HEADLINE in HEADLINES and headline_pages(results, readme) == {}
    # the headline of Table 2's recipe on its own folder's page
    own = results / HEADLINES["headline"] / "README.md"
    own.parent.mkdir(parents=True)
    own.write_text("<!-- headline:begin -->\n<!-- headline:end -->\n")
    assert headline_pages(results, readme) == {"headline": [own]}
    own.unlink()
    page = results / HEADLINES["headline_scratch"] / "README.md"
    page.parent.mkdir(parents=True)
    page.write_text("text\n<!-- headline_scratch:begin -->\n<!-- headline_scratch:end -->\n")
    assert headline_pages(results, readme) == {"headline_scratch": [page]}
    readme.write_text(readme.read_text() + "<!-- headline_scratch:begin -->\n<!-- headline_scratch:end -->\n")
    assert headline_pages(results, readme) == {"headline_scratch": [readme, page]}
