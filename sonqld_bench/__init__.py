"""Benchmarks of the SONQL core on the paper's mountain car: `sonqld bench mountain-car`.

A package apart from `sonqld`, whose modules are the processes a robot runs: nothing in the
daemon, the learner or the plants imports it, and it needs the `bench` extra (matplotlib,
rich, numba, gymnasium), which a robot does not install.
"""
