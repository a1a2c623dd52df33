"""Peers of the JAX closed loop for `jaxbrace.experiments.bench`: the same model, controller
and scenario written the way a researcher would first write it (NumPy in a Python loop),
and the same source compiled with Numba. In the package (not benchmarks/) so that the
benchmark runs after a plain `pip install .`."""
