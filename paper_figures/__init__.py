"""Regenerate the paper's Table 2 and Fig. 3-5 (docs/spec.md §11) from files under results/.

Two stages, both driven by the experiment registry results/experiments.json
(`paper_figures.experiments`):

1. `python -m paper_figures evaluate EXPERIMENT`: `benchmark.evaluate.evaluate` for every entry and UAV
   count -> results/<experiment>/episodes/<entry>.csv (entries without a checkpoint are skipped and
   listed in results/<experiment>/missing.json).
2. `python -m paper_figures report EXPERIMENT`: results/<experiment>/summary.csv, <experiment>.md and
   paper_figures/<experiment>.png/.pdf (`paper_figures.tables`, `paper_figures.figures`).

`python -m paper_figures energy-sweep` and `fig-energy` (`paper_figures.energy`, `paper_figures.energy_figure`)
are the energy-budget sweep's two stages: results/energy/energy_sweep.csv, then paper_figures/fig_energy.png/.pdf
from that CSV alone.

`python -m paper_figures thresholds derive|check` (`paper_figures.thresholds`) turns the full
evaluation into CI thresholds and checks the shipped agents against them. Make targets: mk/reproduce.mk.
"""
