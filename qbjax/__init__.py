"""qbjax: JAX-vectorised Monte Carlo robustness studies of Qball-X4 quadrotor controllers."""

__version__ = "0.1.0"


def __getattr__(name):
    # `qbjax.sweep.run(...)` and `qbjax.SweepResult` without importing JAX or pandas at
    # `import qbjax`: the sweep package, and its machinery, load on first use.
    if name in ("sweep", "SweepResult"):
        import importlib

        module = importlib.import_module("qbjax.sweep")
        return module if name == "sweep" else module.SweepResult
    raise AttributeError(f"module 'qbjax' has no attribute {name!r}")
