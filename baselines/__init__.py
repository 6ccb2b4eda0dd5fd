"""Baselines of the benchmark, each a `benchmark.policy.Policy`.

Modules (nothing is imported here, so `import baselines.<module>` loads only what it needs):
    random_policy: uniform random actions (the floor).
    frontier: classical energy-aware multi-UAV frontier exploration (non-learned).
    half_energy: the paper's Fig. 3 baseline, an inner policy that retraces its path at half energy.
    map_aware: an upper bound, NOT a competitor: plans on the TRUE map (obstacles, distances home).
"""
