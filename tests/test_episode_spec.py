"""benchmark.env.EpisodeSpec (world, penalty, difficulty in one validated value) and TrainConfig's
nested fields (episode, speed): validation, the flat and nested config forms, old configs, --set."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from agents.config import (FIELD_NAMES, FLAT_NAMES, PRESETS, SpeedConfig, config_from_dict, make_config, parse_field,
                           with_overrides)
from benchmark.env import (DEFAULT_DIFFICULTY, DEFAULT_PENALTY, DEFAULT_WORLD, PENALTIES, WORLD_PRESETS, EpisodeSpec,
                           EpisodeSpecError, world_preset)

ROOT = Path(__file__).resolve().parents[1]
OLD_RUN = ROOT / "results" / "runs" / "table2" / "global_local+centering" / "config.json"


def test_episode_spec_defaults_are_the_default_constants_and_build_the_world():
    spec = EpisodeSpec()
    assert (spec.world, spec.penalty, spec.difficulty) == (DEFAULT_WORLD, DEFAULT_PENALTY, DEFAULT_DIFFICULTY)
    tight = EpisodeSpec("tight", "euclidean", [2, 1])
    assert tight.difficulty == (2, 1) and tight.world_config() == world_preset("tight", "euclidean")
    assert tight.override(penalty="constant") == EpisodeSpec("tight", "constant", (2, 1))
    assert tight.override() == tight and json.loads(json.dumps(tight.to_dict())) == {
        "world": "tight", "penalty": "euclidean", "difficulty": [2, 1]}
    assert PRESETS["paper"].episode == spec


@pytest.mark.parametrize("kwargs,argument,allowed", [
    ({"world": "moon"}, "world", WORLD_PRESETS),
    ({"penalty": "cubic"}, "penalty", PENALTIES),
    ({"difficulty": (1, 3)}, "difficulty", ("{1, 2}",)),
    ({"difficulty": (1,)}, "difficulty", ("{1, 2}",)),
    ({"difficulty": "11"}, "difficulty", ("{1, 2}",)),
])
def test_a_bad_episode_spec_names_the_argument_and_the_allowed_values(kwargs, argument, allowed):
    with pytest.raises(EpisodeSpecError) as err:
        EpisodeSpec(**kwargs)
    assert err.value.argument == argument and str(err.value).startswith(f"{argument}=")
    assert all(str(a) in str(err.value) for a in allowed), str(err.value)
    with pytest.raises(ValueError, match=f"^{argument}="):  # also through a config
        make_config("smoke", **kwargs)


def test_a_bad_flag_of_a_cli_names_the_flag():
    from benchmark.flags import episode_spec

    assert episode_spec("tight", None, [2, 2]) == EpisodeSpec("tight", DEFAULT_PENALTY, (2, 2))
    for args, flag in (((None, "cubic", None), "--penalty"), (("moon", None, None), "--world"),
                       ((None, None, [3, 1]), "--difficulty")):
        with pytest.raises(ValueError, match=f"^{flag}: "):
            episode_spec(*args)


def test_config_round_trips_through_the_flat_and_the_nested_form():
    cfg = make_config("cpu", world="tight", penalty="euclidean", difficulty=(2, 1), precision="bf16", threads=2,
                      seed=3, eval_action_selections="greedy,epsilon:0.1")
    assert cfg.episode == EpisodeSpec("tight", "euclidean", (2, 1))
    assert (cfg.speed.precision, cfg.speed.threads, cfg.speed.channels_last) == ("bf16", 2, True)
    flat = json.loads(json.dumps(cfg.to_dict()))
    assert tuple(flat) == FIELD_NAMES and "episode" not in flat and "speed" not in flat
    assert flat["penalty"] == "euclidean" and flat["difficulty"] == [2, 1] and flat["precision"] == "bf16"
    assert config_from_dict(flat) == cfg
    nested = {k: v for k, v in flat.items() if k not in FLAT_NAMES}
    nested |= {"episode": cfg.episode.to_dict(), "speed": asdict(cfg.speed)}
    assert config_from_dict(json.loads(json.dumps(nested))) == cfg
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        config_from_dict({**flat, "colour": "red"})


def test_an_old_flat_config_json_of_results_loads_unchanged():
    """A committed run record (written before the nesting, without later fields) reads as the same values."""
    train = json.loads(OLD_RUN.read_text())["train"]
    cfg = config_from_dict(train)
    assert cfg.episode == EpisodeSpec(train["world"], train["penalty"], tuple(train["difficulty"]))
    assert cfg.speed == SpeedConfig(**{k: train[k] for k in asdict(cfg.speed) if k in train})
    assert {k: cfg.to_dict()[k] for k in train} == train


def test_flat_names_reach_the_nested_fields():
    """--set penalty=..., --set precision=..., make_config(world=...) and a resumed run's threads."""
    from suite.train_cli import parse_overrides

    got = parse_overrides(["penalty=euclidean", "difficulty=2,2", "precision=auto", "compile_mode=max-autotune"])
    cfg = make_config("smoke", **got)
    assert cfg.episode == EpisodeSpec(DEFAULT_WORLD, "euclidean", (2, 2))
    assert (cfg.speed.precision, cfg.speed.compile_mode) == ("auto", "max-autotune")
    spec = EpisodeSpec("tight", "manhattan", (1, 2))
    assert make_config("smoke", episode=spec).episode == spec
    assert make_config("smoke", episode=spec, penalty="constant").episode.penalty == "constant"  # the entry wins
    assert with_overrides(cfg, threads=2, device="cpu").speed.threads == 2
    assert parse_field("precision", "bf16") == "bf16" and parse_field("difficulty", [1, 2]) == (1, 2)
    for name in ("episode", "speed", "colour"):
        with pytest.raises(ValueError, match="unknown TrainConfig field"):
            parse_field(name, "x")
    with pytest.raises(ValueError, match="precision='fp16' is not valid"):
        make_config("smoke", precision="fp16")


def test_train_cli_builds_one_episode_spec_from_set_and_the_flags(monkeypatch, capsys, tmp_path):
    """--set penalty=... reaches the run's config; a named flag wins over --set; nothing trains here."""
    import agents.run
    from suite.train_cli import main_train

    seen = []
    monkeypatch.setattr(agents.run, "train", lambda cfg, out, **kw: seen.append(cfg) or Path(out or "x"))
    out = str(tmp_path / "r")
    assert main_train(["--preset", "smoke", "--set", "penalty=euclidean", "--set", "precision=auto", "--out", out]) == 0
    assert seen[-1].episode == EpisodeSpec(DEFAULT_WORLD, "euclidean", DEFAULT_DIFFICULTY)
    assert seen[-1].speed.precision == "auto"
    assert main_train(["--preset", "smoke", "--set", "penalty=euclidean", "--penalty", "manhattan", "--world",
                       "tight", "--difficulty", "2", "1", "--out", out]) == 0
    assert seen[-1].episode == EpisodeSpec("tight", "manhattan", (2, 1))
    assert main_train(["--preset", "smoke", "--difficulty", "3", "1", "--out", out]) == 2
    assert "--difficulty: difficulty=[3, 1]" in capsys.readouterr().err


def test_the_harness_takes_the_spec_whole_or_its_entries():
    from baselines.random_policy import RandomPolicy
    from benchmark.evaluate import evaluate

    spec = EpisodeSpec("tight", "euclidean", (2, 1))
    whole = evaluate(RandomPolicy(1), spec=spec, uavs=(2,), episodes=2, progress=False)
    loose = evaluate(RandomPolicy(1), uavs=(2,), episodes=2, world="tight", penalty="euclidean", difficulty=(2, 1),
                     progress=False)
    assert whole.equals(loose) and set(whole["world"]) == {"tight"} and set(whole["difficulty"]) == {"2,1"}
    assert set(whole["penalty"]) == {"euclidean"}
