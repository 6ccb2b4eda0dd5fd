"""Learning agents of the RTN-Explorer benchmark.

Modules:
    processing: map centering and global/local views (paper Section 4.2, docs/spec.md §8).
    network: the Q-network of Fig. 2 / Table 1 (docs/spec.md §9) for the four Table 2 variants.

Nothing is imported here, so that ``import agents.<module>`` loads only what it needs.
"""
