"""The composition root: the only modules that know every implementation.

The layers, each importing only those before it (tests/test_layout.py checks every module):
the world (`benchmark/env/`) <- the harness (the rest of `benchmark/`) <- the agent (`agents/`) and
the baselines (`baselines/`), which never import each other <- this package, which wires names to
them. `benchmark/__main__.py`, the documented door `python -m benchmark <command>`, only hands its
argv to `suite.__main__.main`.

Modules (nothing is imported here, so `import suite.<module>` loads only what it needs):
    __main__: the command table of `python -m benchmark <command>` (also `python -m suite <command>`).
    registry: policy names -> the agent's and the baselines' implementations.
    evaluate_cli: `evaluate`; failures_cli: `diagnose failures`; diagnose_cli: `diagnose`.
    train_cli: `train` and `params`.
    sweep: `sweep`, train and evaluate a grid of configurations.
    bench: `bench`, the speed figures.
"""
