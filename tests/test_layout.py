"""The layout is the architecture: who may import whom (read from the source with `ast`, nothing is run).

Every module of the project belongs to one layer and imports only the layers `LAYERS` gives it:

- the world, `benchmark/env/`: nothing of the project outside itself;
- the harness, the rest of `benchmark/`: the world and itself (it takes a policy and knows no implementation);
- `agents/` and `baselines/`: the world, the harness and themselves; they never import each other;
- `suite/`, the composition root: all of the above (it alone wires names to implementations), not
  `paper_figures/`;
- `paper_figures/`: the world, the harness and `suite` (stage 1 builds its policies through
  `suite.registry`); stage 2 (`paper_figures/figures.py`, `tables.py`, `energy_figure.py`, `leaderboard.py`, `readme.py`) imports no
  policy implementation and not `suite`;
- the door `benchmark/__main__.py` (`python -m benchmark`): `suite.__main__` and nothing else of the
  project. It is the one module below `suite/` that imports it.

An import counts wherever it is (module level or inside a function), relative ones resolved against
their package, and so does a module named as text for `importlib` (`"suite.bench"`,
`"agents.bench:section"`). `mcap` and `rerun` are imported only by the recording module.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("benchmark", "agents", "baselines", "suite", "paper_figures")
NOT_PROJECT = ("tests", "results", "runs", "docs", "mk", "build")
"""Top-level folders holding no module of the project (everything else with Python files is checked)."""
DOOR = "benchmark/__main__.py"
RECORDING = "benchmark/recording.py"
STAGE_2 = ("paper_figures/figures.py", "paper_figures/tables.py", "paper_figures/energy_figure.py",
           "paper_figures/leaderboard.py", "paper_figures/readme.py")
LAYERS = {
    "world": {"world"},
    "harness": {"world", "harness"},
    "agents": {"world", "harness", "agents"},
    "baselines": {"world", "harness", "baselines"},
    "suite": {"world", "harness", "agents", "baselines", "suite"},
    "paper_figures": {"world", "harness", "suite", "paper_figures"},
    "door": {"suite"},
}
"""layer -> the layers its modules may import."""
_MODULE_TEXT = re.compile(r"(?:%s)(?:\.\w+)+(?::\w+)?" % "|".join(PROJECT))


def _is_module(name: str, root: Path) -> bool:
    p = root.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def imports(path: Path, root: Path = ROOT) -> set[str]:
    """Absolute module names imported anywhere in `path` (relative imports resolved against its package;
    `from package import module` also names the module; a string constant that is exactly a project
    module's name, optionally with `:function`, counts as an import of it)."""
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
                mod = node.module
                out.add(mod)
            if node.module:
                out |= {f"{mod}.{a.name}" for a in node.names if _is_module(f"{mod}.{a.name}", root)}
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_TEXT.fullmatch(node.value):
            name = node.value.split(":")[0]
            if _is_module(name, root):
                out.add(name)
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


def layer(module: str) -> str | None:
    """The layer of a module name; None for one outside the project (the standard library, numpy, ...)."""
    parts = module.split(".")
    if parts[0] == "benchmark":
        return {"env": "world", "__main__": "door"}.get(parts[1] if len(parts) > 1 else "", "harness")
    return parts[0] if parts[0] in PROJECT else None


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_files(root: Path = ROOT) -> list[Path]:
    """Every Python file of the project: all of them under the top-level folders not in NOT_PROJECT."""
    files = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith(".") or entry.name in NOT_PROJECT or entry.name.endswith(".egg-info"):
            continue
        files += [entry] if entry.suffix == ".py" else sorted(entry.rglob("*.py")) if entry.is_dir() else []
    return files


def in_layer(name: str, root: Path = ROOT) -> list[Path]:
    return [f for f in project_files(root) if layer(module_name(f, root)) == name]


def contract(root: Path = ROOT) -> dict[str, list[str]]:
    """Every import the layer contract forbids, per file: {path: [module, ...]} (empty: the contract holds)."""
    bad = {}
    for f in project_files(root):
        rel = f.relative_to(root).as_posix()
        own = layer(module_name(f, root))
        if own is None:
            bad[rel] = ["<a module outside every layer>"]
            continue
        wrong = set()
        for m in imports(f, root):
            lay = layer(m)
            if lay is not None and lay not in LAYERS[own]:
                wrong.add(m)
            if own == "door" and lay is not None and m != "suite.__main__":
                wrong.add(m)
            if rel in STAGE_2 and lay in ("agents", "baselines", "suite"):
                wrong.add(m)
            if top(m) in ("mcap", "rerun") and rel != RECORDING:
                wrong.add(m)
        if wrong:
            bad[rel] = sorted(wrong)
    return bad


def test_every_module_of_the_project_keeps_the_layer_contract():
    files = project_files()
    assert {layer(module_name(f)) for f in files} == set(LAYERS), "a layer without modules, or a module outside them"
    bad = contract()
    assert not bad, bad


@pytest.mark.parametrize("name", sorted(LAYERS))
def test_each_layer_imports_only_the_layers_it_may(name):
    files = in_layer(name)
    assert files, name
    bad = offending(files, lambda m: layer(m) is None or layer(m) in LAYERS[name])
    assert not bad, bad


def test_the_world_imports_nothing_of_the_project():
    assert set(sources("benchmark/env/*.py")) <= set(in_layer("world"))
    bad = offending(in_layer("world"), lambda m: top(m) not in PROJECT or m.startswith("benchmark.env"))
    assert not bad, bad


@pytest.mark.parametrize("package,other", [("agents", "baselines"), ("baselines", "agents")])
def test_agents_and_baselines_never_import_each_other(package, other):
    bad = offending(sources(f"{package}/**/*.py"), lambda m: top(m) != other)
    assert not bad, bad


def test_agents_and_baselines_import_only_the_harness_and_themselves():
    for package in ("agents", "baselines"):
        bad = offending(sources(f"{package}/**/*.py"),
                        lambda m: top(m) not in PROJECT or top(m) == package
                        or (top(m) == "benchmark" and m != "benchmark.__main__"))
        assert not bad, (package, bad)


def test_the_harness_takes_a_policy_and_imports_no_implementation():
    files = in_layer("harness")
    assert set(sources("benchmark/evaluate.py", "benchmark/policy.py", "benchmark/stats.py",
                       "benchmark/failures.py")) <= set(files)
    bad = offending(files, lambda m: top(m) not in ("agents", "baselines", "suite", "paper_figures"))
    assert not bad, bad


def test_nothing_below_the_composition_root_imports_it():
    files = [f for name in ("world", "harness", "agents", "baselines") for f in in_layer(name)]
    assert ROOT / DOOR not in files
    bad = offending(files, lambda m: top(m) != "suite")
    assert not bad, bad


def test_the_door_only_hands_argv_to_the_suite():
    """`benchmark/__main__.py`, the single exception of the contract, imports `suite.__main__` and
    nothing else of the project, and says so."""
    door = ROOT / DOOR
    assert {m for m in imports(door) if layer(m) is not None} == {"suite.__main__"}
    assert "exception" in ast.get_docstring(ast.parse(door.read_text()))


def test_every_command_runs_a_module_the_checker_sees():
    """The command table names its modules as text: each exists, and `imports` counts it."""
    tree = ast.parse((ROOT / "suite" / "__main__.py").read_text())
    table = next(ast.literal_eval(n.value) for n in tree.body
                 if isinstance(n, ast.Assign) and [t.id for t in n.targets] == ["COMMANDS"])
    modules = {module for module, _ in table.values()}
    assert all(_is_module(m, ROOT) for m in modules), modules
    assert modules <= imports(ROOT / "suite" / "__main__.py")
    assert {"train", "evaluate", "sweep", "bench", "diagnose", "params"} <= set(table)


def test_the_composition_root_knows_every_implementation():
    seen = {top(m) for f in in_layer("suite") for m in imports(f)}
    assert {"agents", "baselines", "benchmark"} <= seen and "paper_figures" not in seen


def test_mcap_and_rerun_only_in_the_recording_module():
    files = [f for f in project_files() if f != ROOT / RECORDING]
    assert set(sources("benchmark/**/*.py", "agents/**/*.py", "baselines/*.py", "paper_figures/*.py",
                       "suite/*.py")) - {ROOT / RECORDING} <= set(files)
    bad = offending(files, lambda m: top(m) not in ("mcap", "rerun"))
    assert not bad, bad
    assert {"mcap", "rerun"} <= {top(m) for m in imports(ROOT / RECORDING)}


def test_figures_and_tables_import_no_policy_implementation():
    bad = offending(sources(*STAGE_2), lambda m: top(m) not in ("agents", "baselines", "suite"))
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


def test_the_contract_catches_a_bad_import_in_every_layer(tmp_path):
    """A project tree of deliberately bad imports (at module level, inside functions, as importlib text,
    `from package import module`): `contract` names every one, and only those."""
    files = {
        "benchmark/__init__.py": "",
        "benchmark/env/__init__.py": "from . import core\n",
        "benchmark/env/core.py": "import numpy\n\ndef f():\n    from ..policy import Policy\n",
        "benchmark/policy.py": "from .env import core\n",
        "benchmark/evaluate.py": "def f():\n    from suite.registry import make_policy\n",
        "benchmark/recording.py": "import mcap\nimport rerun\n",
        "benchmark/__main__.py": "from suite.__main__ import main\nfrom benchmark import policy\n",
        "agents/__init__.py": "",
        "agents/policy.py": "from benchmark import __main__\nfrom benchmark.policy import Policy\n",
        "agents/net.py": "def f():\n    import baselines.frontier\n",
        "baselines/__init__.py": "",
        "baselines/frontier.py": "import mcap\nfrom agents.policy import LAND\n",
        "suite/__init__.py": "",
        "suite/__main__.py": 'COMMANDS = {"x": ("benchmark.__main__", "")}\n',
        "suite/registry.py": "import agents.policy, baselines.frontier\nfrom benchmark import evaluate\n",
        "suite/cli.py": "from paper_figures import tables\n",
        "paper_figures/__init__.py": "",
        "paper_figures/experiments.py": "from suite.registry import make_policy\nimport agents.net\n",
        "paper_figures/tables.py": "from suite import registry\nfrom .experiments import make_policy\n",
        "paper_figures/figures.py": 'SECTION = "baselines.frontier:FrontierPolicy"\n',
        "stray/tool.py": "",
        "tests/test_x.py": "import suite.registry\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert contract(tmp_path) == {
        "benchmark/env/core.py": ["benchmark.policy"],
        "benchmark/evaluate.py": ["suite.registry"],
        "benchmark/__main__.py": ["benchmark", "benchmark.policy"],
        "agents/policy.py": ["benchmark.__main__"],
        "agents/net.py": ["baselines.frontier"],
        "baselines/frontier.py": ["agents.policy", "mcap"],
        "suite/__main__.py": ["benchmark.__main__"],
        "suite/cli.py": ["paper_figures", "paper_figures.tables"],
        "paper_figures/experiments.py": ["agents.net"],
        "paper_figures/tables.py": ["suite", "suite.registry"],
        "paper_figures/figures.py": ["baselines.frontier"],
        "stray/tool.py": ["<a module outside every layer>"],
    }
