"""Deterministic simulation of the whole system: the real learner and actors in one process, on a simulated
network and clock, every choice drawn from one seed (after FoundationDB's and TigerBeetle's simulators).

`network` (the in-memory transport and the scheduler), `processes` (the roles wired as their shells wire them),
`faults` (what a seed may draw), `invariants` (what every run must hold), `world` (one run: `simulate(seed)`).
"""
