"""`python -m paper_figures <command>`: regenerate the paper's Table 2 and Fig. 3-5 (docs/spec.md §11).

    evaluate EXPERIMENT|all [--episodes N] [--seed S] [--record]   stage 1: results/<exp>/episodes/*.csv
    report EXPERIMENT|all                                           stage 2: summary.csv, <exp>.md, figures
    thresholds derive [--episodes n_ci]                             results/thresholds.csv
    thresholds check [--episodes n_ci] [--policies ...] [--policy P --judge-as Q]
    kernel-paths EXPERIMENT|all [--path P]                         differences to another kernel path's tables
    energy-sweep [--budgets B ...] [--uavs N ...] [--episodes N]    the energy-budget sweep, stage 1:
                                                                    results/energy/episodes/*.csv, energy_sweep.csv
    fig-energy                                                      its stage 2: paper_figures/fig_energy.png/.pdf
                                                                    from results/energy/energy_sweep.csv alone
    leaderboard [--check] [--commands]                              README.md's leaderboard from results/ (stage 2;
                                                                    rows: results/leaderboard/rows.json)
    readme [--check]                                                README.md's generated regions: headline, Table 2, leaderboard
    list                                                            the registry and what exists

Every command takes --results DIR (default ./results) and --registry FILE (default
<results>/experiments.json, else the repository's results/experiments.json).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .experiments import DEFAULT_RESULTS, DEFAULT_THREADS, RegistryError, load_registry, run_stage1, select_experiments


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", default=str(DEFAULT_RESULTS), help="results folder (default ./results)")
    p.add_argument("--registry", default=None, help="experiment registry (default <results>/experiments.json, "
                                                     "else the repository's)")


def _parser() -> argparse.ArgumentParser:
    from suite.registry import POLICY_NAMES
    p = argparse.ArgumentParser(prog="python -m paper_figures", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="stage 1: per-episode CSVs of every entry")
    ev.add_argument("experiments", nargs="+", metavar="EXPERIMENT", help="table2, fig3, fig4, fig5 or all")
    ev.add_argument("--episodes", type=int, default=None, help="episodes per UAV count (default: the registry's, 100)")
    ev.add_argument("--seed", type=int, default=None, help="episode stream seed (default: the registry's, 0)")
    ev.add_argument("--uavs", type=int, nargs="+", default=None, help="UAV counts (default 2 3 4 5 6)")
    ev.add_argument("--record", action="store_true", help="also write MCAP recordings to results/<exp>/recordings/")
    ev.add_argument("--policies", nargs="+", default=None, choices=POLICY_NAMES, help="only entries of these policies")
    ev.add_argument("--entries", nargs="+", default=None, help="only these entries (of a single experiment)")
    ev.add_argument("--device", default="auto", help="torch device of the RTN (auto, cpu, cuda)")
    ev.add_argument("--batch-size", type=int, default=256, help="episodes run together")
    ev.add_argument("--threads", type=int, default=DEFAULT_THREADS,
                    help=f"torch threads of the RTN (default {DEFAULT_THREADS}; 0 = torch's default)")
    ev.add_argument("--reuse", action="store_true",
                    help="keep an entry's saved table when an identical evaluation (same checkpoint, seeds, episodes) "
                         "is on disk, instead of evaluating it again (the default)")
    ev.add_argument("--progress", action="store_true", help="progress bars")
    ev.add_argument("--jobs", type=int, default=1,
                    help="worker processes: the (entry, UAV count) evaluations run in parallel (default 1; "
                         "not with --record)")
    _common(ev)

    rp = sub.add_parser("report", help="stage 2: summary.csv, markdown table and figures")
    rp.add_argument("experiments", nargs="+", metavar="EXPERIMENT", help="table2, fig3, fig4, fig5 or all")
    rp.add_argument("--figures", default=None,
                    help="figure folder (default paper_figures/ with the default --results, else <results>/figures)")
    rp.add_argument("--no-figures", action="store_true", help="tables only")
    _common(rp)

    th = sub.add_parser("thresholds", help="CI thresholds: derive from the full evaluation, or check against them")
    tsub = th.add_subparsers(dest="action", required=True)
    de = tsub.add_parser("derive", help="write results/thresholds.csv from results/<exp>/summary.csv")
    de.add_argument("--episodes", type=int, default=None, help="n_ci: episodes per UAV count of the check (default 10)")
    de.add_argument("--seed", type=int, default=None, help="seed of the check (default: the evaluation's)")
    de.add_argument("--policies", nargs="+", default=None, choices=POLICY_NAMES,
                    help="policies that get thresholds (default rtn half_energy_return frontier)")
    de.add_argument("--action-selections", nargs="+", default=None, metavar="SEL",
                    help="action selections of learned entries that get thresholds (default greedy)")
    de.add_argument("--experiments", nargs="+", default=None, help="default all")
    de.add_argument("--out", default=None, help="default <results>/thresholds.csv")
    _common(de)
    ck = tsub.add_parser("check", help="evaluate the shipped checkpoints and the frontier baseline; exit 1 on a shortfall")
    ck.add_argument("--episodes", type=int, default=None, help="n_ci (default: the thresholds file's)")
    ck.add_argument("--seed", type=int, default=None, help="default: the thresholds file's")
    ck.add_argument("--policies", nargs="+", default=None, choices=POLICY_NAMES, help="only rows of these policies")
    ck.add_argument("--policy", default=None, choices=POLICY_NAMES, help="run this policy in place of --judge-as")
    ck.add_argument("--judge-as", default=None, choices=POLICY_NAMES,
                    help="judge --policy against this policy's thresholds (e.g. --policy random --judge-as frontier)")
    ck.add_argument("--thresholds", default=None, help="default <results>/thresholds.csv")
    ck.add_argument("--device", default="cpu", help="torch device of the RTN (default cpu)")
    ck.add_argument("--threads", type=int, default=DEFAULT_THREADS,
                    help=f"torch threads of the RTN (default {DEFAULT_THREADS}; 0 = torch's default)")
    ck.add_argument("--jobs", type=int, default=1,
                    help="worker processes: the evaluations (a learned entry's UAV counts apart) run in parallel")
    ck.add_argument("--out", default=None, help="also write the check table as CSV here")
    ck.add_argument("--progress", action="store_true")
    _common(ck)

    kp = sub.add_parser("kernel-paths", help="the current tables against another kernel path's evaluation "
                                              "(results/kernel_paths/<path>/): differing episodes, moved cells")
    kp.add_argument("experiments", nargs="+", metavar="EXPERIMENT", help="table2, fig3, fig4, fig5 or all")
    kp.add_argument("--path", default="bf16-native", help="the folder under results/kernel_paths/ (default bf16-native)")
    _common(kp)

    ri = sub.add_parser("results-index", help="write results/README.md from the files under results/ "
                                              "(published agents, bench files); --check: exit 1 if stale")
    ri.add_argument("--check", action="store_true", help="only compare; exit 1 when results/README.md is stale")
    _common(ri)

    lb = sub.add_parser("leaderboard", help="rewrite README.md's leaderboard from results/ (rows: "
                                            "results/leaderboard/rows.json); --check: exit 1 if stale")
    lb.add_argument("--check", action="store_true", help="only compare; exit 1 when the README's table is stale")
    lb.add_argument("--commands", action="store_true",
                    help="print the `python -m benchmark evaluate` command of every missing cell, one a line, "
                         "and write nothing (what `make leaderboard` runs)")
    lb.add_argument("--python", default="python", help="the interpreter the printed commands name (default python)")
    lb.add_argument("--readme", default=None, help="the file to rewrite (default: README.md beside the results folder)")
    _common(lb)

    rd = sub.add_parser("readme", help="rewrite README.md's generated regions from results/: the headline (from "
                                       "results/cpu_anneal/; the seeds trained from scratch from "
                                       "results/cpu_anneal_scratch/ where the README has that region), Table 2 "
                                       "(from results/table2/summary.csv) and the leaderboard; --check: exit 1 if "
                                       "stale")
    rd.add_argument("--check", action="store_true", help="only compare; exit 1 when a region is stale")
    rd.add_argument("--readme", default=None, help="the file to rewrite (default: README.md beside the results folder)")
    _common(rd)

    es = sub.add_parser("energy-sweep", help="the energy-budget sweep, stage 1: every entry of "
                                             "results/energy/sweep.json at every budget -> results/energy/")
    es.add_argument("--budgets", type=int, nargs="+", default=None, metavar="B",
                    help="initial energies [B, B+50] (default: the spec's, 100 150 200 250 300 400)")
    es.add_argument("--uavs", type=int, nargs="+", default=None, help="UAV counts (default: the spec's, 2 4)")
    es.add_argument("--episodes", type=int, default=None, help="episodes per cell (default: the spec's, 50)")
    es.add_argument("--seed", type=int, default=None, help="episode stream seed (default: the spec's, 0: the test stream)")
    es.add_argument("--policies", nargs="+", default=None, choices=POLICY_NAMES, help="only entries of these policies")
    es.add_argument("--entries", nargs="+", default=None, help="only these entries")
    es.add_argument("--spec", default=None, help="sweep spec (default <results>/energy/sweep.json, else the "
                                                 "repository's)")
    es.add_argument("--device", default="auto", help="torch device of the RTN (auto, cpu, cuda)")
    es.add_argument("--batch-size", type=int, default=256, help="episodes run together")
    es.add_argument("--threads", type=int, default=DEFAULT_THREADS,
                    help=f"torch threads of the RTN per process (default {DEFAULT_THREADS}; 0 = torch's default)")
    es.add_argument("--jobs", type=int, default=1, help="worker processes: the (entry, budget, UAV count) cells run "
                                                        "in parallel (default 1)")
    es.add_argument("--reuse", action="store_true", help="keep an entry whose saved table has the same key instead "
                                                         "of evaluating it again (the default)")
    es.add_argument("--progress", action="store_true", help="progress bars (with --jobs 1)")
    _common(es)

    fe = sub.add_parser("fig-energy", help="the energy-budget sweep, stage 2: the figure from "
                                           "results/energy/energy_sweep.csv alone")
    fe.add_argument("--csv", default=None, help="the sweep's summary (default <results>/energy/energy_sweep.csv)")
    fe.add_argument("--figures", default=None,
                    help="figure folder (default paper_figures/ with the default --results, else <results>/figures)")
    _common(fe)

    ls = sub.add_parser("list", help="the registry: entries, checkpoints and what exists")
    ls.add_argument("--json", action="store_true")
    _common(ls)
    return p


def _figures_dir(args) -> Path | None:
    if args.figures is not None:
        return Path(args.figures)
    if Path(args.results).resolve() == DEFAULT_RESULTS.resolve():
        return None  # paper_figures/
    return Path(args.results) / "figures"


def main(argv=None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.command == "thresholds":
            from . import thresholds as th
            if args.action == "derive":
                out, rows = th.derive(args.results, n_ci=th.DEFAULT_N_CI if args.episodes is None else args.episodes,
                                      seed=args.seed, policies=tuple(args.policies or th.DEFAULT_POLICIES),
                                      experiments=args.experiments, registry=args.registry, out=args.out,
                                      selections=tuple(args.action_selections or th.DEFAULT_SELECTIONS))
                print(f"wrote {out} ({len(rows)} thresholds)")
                return 0
            code, _ = th.check(args.results, thresholds=args.thresholds, n_ci=args.episodes, seed=args.seed,
                               policies=args.policies, judge_as=args.judge_as, policy=args.policy,
                               registry=args.registry, device=args.device, out=args.out, progress=args.progress,
                               threads=args.threads, jobs=args.jobs)
            return code
        if args.command == "results-index":
            from .results_index import write
            path, current = write(args.results, check=args.check)
            print(f"{path} is {'current' if current else ('stale' if args.check else 'written')}")
            return 1 if args.check and not current else 0
        if args.command == "leaderboard":
            from .leaderboard import missing_commands, update
            if args.commands:
                for line in missing_commands(args.results, python=args.python):
                    print(line)
                return 0
            path, current = update(args.results, args.readme, check=args.check)
            print(f"{path}: the leaderboard is {'current' if current else ('stale' if args.check else 'written')}")
            return 1 if args.check and not current else 0
        if args.command == "readme":
            from .leaderboard import update
            from .readme import README_HEADLINE, default_readme, headline_pages, update_headline, update_table2
            stale = []
            readme = args.readme if args.readme is not None else default_readme(args.results)
            regions = [(README_HEADLINE, update_headline(args.results, readme, check=args.check))]
            for name, pages in headline_pages(args.results, readme).items():  # the others, where a page shows them
                for page in pages:
                    regions.append((name, update_headline(args.results, page, check=args.check, name=name)))
            regions += [("table2", update_table2(args.results, readme, check=args.check)),
                        ("leaderboard", update(args.results, readme, check=args.check))]
            for name, (path, current) in regions:
                print(f"{path}: the {name} region is {'current' if current else ('stale' if args.check else 'written')}")
                stale += [] if current else [name]
            return 1 if args.check and stale else 0
        if args.command == "energy-sweep":
            from .energy import run_sweep
            rep = run_sweep(args.results, spec=args.spec, budgets=args.budgets, uavs=args.uavs,
                            episodes=args.episodes, seed=args.seed, policies=args.policies, entries=args.entries,
                            device=args.device, batch_size=args.batch_size, threads=args.threads, jobs=args.jobs,
                            reuse=args.reuse, progress=args.progress)
            print(f"fig-energy: evaluated {len(rep['evaluated'])}, reused {len(rep['reused'])}, missing "
                  f"{len(rep['missing'])} ({', '.join(rep['missing']) or '-'}), failed {len(rep['failed'])}"
                  f"{' (' + ', '.join(rep['failed']) + ')' if rep['failed'] else ''}; "
                  f"{rep['seconds']['total']:.1f} s; wrote {rep['summary']}")
            return 1 if rep["failed"] else 0
        if args.command == "fig-energy":
            from .energy_figure import draw
            from .energy import summary_path
            csv_path = Path(args.csv) if args.csv else summary_path(args.results)
            if not csv_path.is_file():
                raise RegistryError(f"no {csv_path}; run python -m paper_figures energy-sweep (make fig-energy) first")
            for path in draw(csv_path, _figures_dir(args)):
                print(f"wrote {path}")
            return 0
        registry = load_registry(args.registry, args.results)
        if args.command == "list":
            return _list(registry, args)
        experiments = select_experiments(registry, args.experiments)
        if args.command == "kernel-paths":
            from .kernel_paths import render
            for exp in experiments:
                print(f"wrote {render(args.results, exp.name, args.path)}")
            return 0
        if args.command == "evaluate":
            if args.entries and len(experiments) != 1:
                raise RegistryError("--entries needs exactly one experiment")
            failed = 0
            for exp in experiments:
                rep = run_stage1(exp, args.results, episodes=args.episodes, seed=args.seed, uavs=args.uavs,
                                 record=args.record, policies=args.policies, entries=args.entries, device=args.device,
                                 batch_size=args.batch_size, reuse=args.reuse, progress=args.progress,
                                 threads=args.threads, jobs=args.jobs)
                secs = rep["seconds"]
                print(f"{exp.name}: evaluated {len(rep['evaluated'])}, reused {len(rep['reused'])}, "
                      f"missing {len(rep['missing'])} ({', '.join(rep['missing']) or '-'}), failed "
                      f"{len(rep['failed'])}; {secs['total']:.1f} s")
                failed += len(rep["failed"])
            return 1 if failed else 0
        from .tables import report
        for exp in experiments:
            for path in report(exp, args.results, _figures_dir(args), figures=not args.no_figures):
                print(f"wrote {path}")
        return 0
    except (RegistryError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _list(registry, args) -> int:
    from .experiments import episodes_csv
    out = {}
    for exp in registry.values():
        out[exp.name] = []
        for e in exp.entries:
            ckpt = e.checkpoint_path(args.results)
            out[exp.name].append({"entry": e.name, "policy": e.policy, "penalty": e.penalty,
                                  "difficulty": list(e.difficulty), "checkpoint": e.checkpoint or "",
                                  "checkpoint_exists": bool(ckpt and ckpt.is_file()),
                                  "evaluated": episodes_csv(args.results, exp.name, e.name).is_file()})
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    for name, entries in out.items():
        print(f"{name}:")
        for e in entries:
            ck = "" if not e["checkpoint"] else (f"  {e['checkpoint']}" + ("" if e["checkpoint_exists"] else
                                                                           " (not trained yet)"))
            print(f"  {e['entry']:<24} {e['policy']:<19} {e['penalty']:<14} [{e['difficulty'][0]},"
                  f"{e['difficulty'][1]}]  {'evaluated' if e['evaluated'] else '-':<9}{ck}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
