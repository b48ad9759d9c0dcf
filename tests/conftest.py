"""How the suite is spread over pytest-xdist workers (``-n auto --dist loadgroup``).

Every test runs in its file's group, so a file's module fixtures are built once on one
worker, as with ``--dist loadfile``. A test marked `slow` is a group of its own instead, so
the few long ones (each controller's gradient check, the tuning run of an own controller)
spread over the workers; they are queued first, so that no worker is left with a long
test at the end while the other idles. With ``-n 0`` the marks are inert.
"""

import pytest

QUICK_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
"""Compiler options of the gradient tests' programs: no LLVM optimisation and XLA:CPU's
older elemental emitters, which compiled the AFTC's float64 reverse pass in 19 s instead of
30 s. The tests compare such a gradient with central differences of another program, with a
gradient compiled alike, or check it finite, so none relies on one lowering's rounding."""


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session, config, items):
    slow, rest = [], []
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            own = item.get_closest_marker("slow") is not None
            item.add_marker(pytest.mark.xdist_group(item.nodeid if own else item.path.name))
            (slow if own else rest).append(item)
        else:
            slow.append(item)
    items[:] = slow + rest
