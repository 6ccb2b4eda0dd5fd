"""The layout is the architecture: who may import whom (read from the source with `ast`, nothing is run).

- `benchmark/env/` is the world: it imports nothing of the project outside itself.
- `agents/` and `baselines/` implement one policy interface and never import each other.
- The evaluation harness (`benchmark/evaluate.py`, `benchmark/policy.py`, `benchmark/stats.py`) takes a
  policy and never imports agents/ or baselines/ (`benchmark/registry.py` wires names to them).
- `mcap` and `rerun` are imported only by the recording module.
- Stage 2 of the reproduction (`paper_figures/figures.py`, `tables.py`) imports no policy implementation.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("benchmark", "agents", "baselines", "paper_figures")


def imports(path: Path, root: Path = ROOT) -> set[str]:
    """Absolute module names imported anywhere in `path` (relative imports resolved against its package)."""
    package = path.relative_to(root).with_suffix("").parts[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ((node.module,) if node.module else ()))
                names = [mod] if node.module else [f"{mod}.{a.name}" for a in node.names]
                out |= set(names)
            else:
                out.add(node.module)
    return out


def sources(*patterns: str) -> list[Path]:
    files = sorted({p for pat in patterns for p in ROOT.glob(pat)})
    assert files, patterns
    return files


def offending(files, allowed, root: Path = ROOT) -> dict[str, list[str]]:
    bad = {}
    for f in files:
        wrong = sorted(m for m in imports(f, root) if not allowed(m))
        if wrong:
            bad[str(f.relative_to(root))] = wrong
    return bad


def top(module: str) -> str:
    return module.split(".")[0]


def test_the_world_imports_nothing_of_the_project():
    bad = offending(sources("benchmark/env/*.py"),
                    lambda m: top(m) not in PROJECT or m.startswith("benchmark.env"))
    assert not bad, bad


@pytest.mark.parametrize("package,other", [("agents", "baselines"), ("baselines", "agents")])
def test_agents_and_baselines_never_import_each_other(package, other):
    bad = offending(sources(f"{package}/**/*.py"), lambda m: top(m) != other)
    assert not bad, bad


def test_the_harness_takes_a_policy_and_imports_no_implementation():
    bad = offending(sources("benchmark/evaluate.py", "benchmark/policy.py", "benchmark/stats.py"),
                    lambda m: top(m) not in ("agents", "baselines"))
    assert not bad, bad


def test_mcap_and_rerun_only_in_the_recording_module():
    files = [f for f in sources("benchmark/**/*.py", "agents/**/*.py", "baselines/*.py", "paper_figures/*.py")
             if f != ROOT / "benchmark" / "recording.py"]
    bad = offending(files, lambda m: top(m) not in ("mcap", "rerun"))
    assert not bad, bad
    assert {"mcap", "rerun"} <= {top(m) for m in imports(ROOT / "benchmark" / "recording.py")}


def test_figures_and_tables_import_no_policy_implementation():
    bad = offending(sources("paper_figures/figures.py", "paper_figures/tables.py"),
                    lambda m: top(m) not in ("agents", "baselines") and m != "benchmark.registry")
    assert not bad, bad


def test_the_checker_sees_relative_and_absolute_imports(tmp_path):
    """The rules above can fail: a world module that imports the harness and an agent is caught."""
    fake = tmp_path / "benchmark" / "env" / "probe.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from ..evaluate import run_episodes\nimport agents.policy\nfrom . import state\n"
                    "def f():\n    from .rules import sense\n")
    assert imports(fake, tmp_path) == {"benchmark.evaluate", "agents.policy", "benchmark.env.state",
                                       "benchmark.env.rules"}
    bad = offending([fake], lambda m: top(m) not in PROJECT or m.startswith("benchmark.env"), tmp_path)
    assert bad == {"benchmark/env/probe.py": ["agents.policy", "benchmark.evaluate"]}
