"""The NumPy peer (`numpy_loop.py`) compiled with Numba: the same source, every function
`numba.njit`-ed, the whole loop of `rollout` in machine code.

A second copy of the numpy_loop module is made and its functions replaced by their
njit-compiled versions inside that copy, so the compiled functions call each other (Numba
resolves a function's globals when it compiles) while `numpy_loop` itself stays plain
NumPy. Needs the optional dependency numba (`pip install .[bench]`); `available()` says
whether it is installed.
"""

import importlib.util
import types

_MODULE = None


def available() -> bool:
    return importlib.util.find_spec("numba") is not None


def module():
    """The compiled copy of numpy_loop (compiles lazily, on the first call of each function)."""
    global _MODULE
    if _MODULE is None:
        import numba

        spec = importlib.util.find_spec("jaxbrace.experiments.peers.numpy_loop")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        for name, obj in list(vars(mod).items()):
            if isinstance(obj, types.FunctionType) and obj.__module__ == mod.__name__ and name != "pack":
                setattr(mod, name, numba.njit(cache=False)(obj))
        _MODULE = mod
    return _MODULE


def rollout(brace, torso, ctrl, scenario, n_steps):
    """numpy_loop.rollout, compiled (same arguments and results)."""
    return module().rollout(brace, torso, ctrl, scenario, n_steps)


def pack(params, scenario):
    from . import numpy_loop

    return numpy_loop.pack(params, scenario)
