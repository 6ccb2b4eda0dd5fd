"""Shared helpers for the world tests: tiny scenarios drawn as ASCII pictures, action arrays, comparisons.

Picture legend (one string per row; row index = y, column index = x, so picture[y][x]):
    '#'       obstacle
    '.'       free cell
    'L'       landing-zone cell
    '0'..'5'  landing-zone cell on which UAV i starts
Spaces are ignored, so rows may be written "L L . #" for readability.
"""
from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from benchmark.env import Action, EnvState, Scenario, WorldConfig, reset, step

U = 6  # UAV slots of the default WorldConfig


def parse(picture):
    """(obstacles [M, M] bool, landing [M, M] bool, starts {uav index: (x, y)}) of an ASCII picture."""
    rows = [row.replace(" ", "") for row in picture]
    m = len(rows)
    assert all(len(r) == m for r in rows), f"picture must be square; row lengths {[len(r) for r in rows]}"
    obstacles = np.zeros((m, m), dtype=bool)
    landing = np.zeros((m, m), dtype=bool)
    starts = {}
    for y, row in enumerate(rows):
        for x, c in enumerate(row):
            if c == "#":
                obstacles[y, x] = True
            elif c == "L":
                landing[y, x] = True
            elif c.isdigit():
                landing[y, x] = True
                assert int(c) not in starts, f"UAV {c} drawn twice"
                starts[int(c)] = (x, y)
            else:
                assert c == ".", f"unknown picture character {c!r}"
    return obstacles, landing, starts


def scenario(picture, energies=50) -> Scenario:
    """A validated Scenario from a picture; UAV i starts on the cell marked with digit i.

    energies: one int for every UAV, or a sequence (one per UAV, in index order).
    """
    obstacles, landing, starts = parse(picture)
    n = len(starts)
    assert sorted(starts) == list(range(n)), f"UAV digits must be 0..n-1; got {sorted(starts)}"
    if np.isscalar(energies):
        energies = (energies,) * n
    return Scenario(obstacles, landing, tuple(starts[i] for i in range(n)), tuple(energies))


def world(size, **kwargs) -> WorldConfig:
    """A WorldConfig for explicit scenarios of width `size`."""
    return WorldConfig(size=size, **kwargs)


def start(pictures, energies=50, config: WorldConfig | None = None, **kwargs):
    """(state, config) after reset of one environment per picture (a single picture is one env)."""
    if isinstance(pictures[0], str):
        pictures = [pictures]
    if np.isscalar(energies) or isinstance(energies[0], (int, np.integer)):
        energies = [energies] * len(pictures)
    scs = [scenario(p, e) for p, e in zip(pictures, energies)]
    cfg = config or world(scs[0].size, **kwargs)
    return reset(scs, cfg), cfg


def acts(*per_env) -> np.ndarray:
    """[E, 6] int64 action array; each argument lists the actions of UAVs 0, 1, ... (rest hover)."""
    out = np.zeros((len(per_env), U), dtype=np.int64)
    for e, a in enumerate(per_env):
        out[e, :len(a)] = a
    return out


def run(state, config, *action_rows):
    """Step a one-env state through `action_rows` (each a list of per-UAV actions); returns (state, results)."""
    results = []
    for row in action_rows:
        state, res = step(state, acts(row), config)
        results.append(res)
    return state, results


def pos(state, env=0):
    """[(x, y), ...] positions of the present UAVs of env `env`."""
    return [tuple(int(v) for v in p) for p in state.position[env][state.present[env]]]


def mask(m, cells):
    """[M, M] bool with True at the (x, y) cells given."""
    out = np.zeros((m, m), dtype=bool)
    for x, y in cells:
        out[y, x] = True
    return out


def block(m, x0, x1, y0, y1):
    """[M, M] bool: the inclusive rectangle x0..x1, y0..y1 clipped to the map."""
    out = np.zeros((m, m), dtype=bool)
    out[max(y0, 0):y1 + 1, max(x0, 0):x1 + 1] = True
    return out


def assert_states_equal(a: EnvState, b: EnvState, where=""):
    for f in fields(EnvState):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.shape == y.shape, f"{where} field {f.name}: shapes {x.shape} != {y.shape}"
        np.testing.assert_array_equal(x, y, err_msg=f"{where} field {f.name}")


def assert_results_equal(a, b, where=""):
    for name in ("reward", "proposed", "applied", "replaced", "was_active", "landed", "crashed",
                 "newly_explored", "done"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{where} {name}")
    assert a.terms.keys() == b.terms.keys()
    for k in a.terms:
        np.testing.assert_array_equal(a.terms[k], b.terms[k], err_msg=f"{where} term {k}")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """One torch thread for the whole suite: on a shared 2-core machine two OpenMP threads stall
    whenever another process holds a core (each parallel region waits for the descheduled thread)."""
    try:
        import torch
    except ImportError:  # the world's tests run without torch
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class ScriptedPolicy:
    """Slot i plays scripts[i][t] at episode step t (hover once the script ends)."""

    name = "scripted"

    def __init__(self, scripts):
        self.scripts = scripts
        self.calls = 0

    def begin(self, state, envs):
        pass

    def act(self, state, obs):
        self.calls += 1
        out = np.zeros(state.active.shape, dtype=np.int64)
        for e in range(state.num_envs):
            t = int(state.t[e])
            for i, script in enumerate(self.scripts):
                out[e, i] = int(script[t]) if t < len(script) else int(Action.HOVER)
        return out

    def describe(self):
        return {"name": self.name, "variant": "v", "checkpoint_sha256": "abc"}
