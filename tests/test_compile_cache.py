"""The on-disk compile cache of sweeps: on by default, reused across seeds and sizes, never a
failure (an unusable folder or a corrupt entry costs a warning and a compile), and the rows
do not depend on whether a program was compiled or loaded.

Every test points the cache at its own temporary folder (``QBJAX_COMPILE_CACHE`` or the
``compile_cache`` argument). The study is the tiny one of test_sweep.py, one controller.
"""

import copy
import warnings

import jax
import numpy as np
import pandas as pd
import pytest
from test_sweep import STUDY

import qbjax.sweep as qsweep
from qbjax.cli.main import main
from qbjax.study import parse_study
from qbjax.study.sampling import sample_scenarios
from qbjax.sweep import compile_cache
from qbjax.sweep import run as sweep
from qbjax.sweep.compile_cache import ENV, DiskCache, default_folder
from qbjax.sweep.loop import _sampler

STUDY1 = {**copy.deepcopy(STUDY), "rollouts": 6, "execution": {"chunk": 1000},
          "record": {"rollouts": 0}}  # two programs: the sampler and the SMC rollout


def entries(folder):
    return sorted(p.name for p in folder.glob("*.xla")) if folder.is_dir() else []


def forget_compiled():
    """Drop this process's compiled programs, as a fresh process would start."""
    compile_cache.forget()


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """The CLI's default run (no cache flag) with the cache folder from the environment."""
    base = tmp_path_factory.mktemp("cc")
    cfg = base / "tiny.yaml"
    import yaml

    cfg.write_text(yaml.safe_dump(STUDY1, sort_keys=False))  # the same program
    cache = base / "cache"
    forget_compiled()
    mp = pytest.MonkeyPatch()
    mp.setenv(ENV, str(cache))
    try:
        assert main(["sweep", str(cfg), "--out", str(base / "out"), "--no-progress"]) == 0
    finally:
        mp.undo()
    return base, cfg, cache, qsweep.SweepResult.load(base / "out")


def test_default_folder(monkeypatch, tmp_path):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_folder() == tmp_path / "qbjax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert str(default_folder()).endswith("/.cache/qbjax/jax")
    monkeypatch.setenv(ENV, "off")
    assert default_folder() is None
    monkeypatch.setenv(ENV, str(tmp_path / "c"))
    assert default_folder() == tmp_path / "c"


def test_on_by_default_and_reused_across_seed_and_n(first):
    base, _, cache, r1 = first
    cc = r1.manifest["runs"][-1]["compile_cache"]
    # Two programs, the sampler and the SMC rollout: both compiled and written.
    assert cc["folder"] == str(cache) and cc["misses"] == 2 and cc["writes"] == 2
    assert len(entries(cache)) == 2
    # Another seed and another size in a fresh start: both programs load, none is written.
    forget_compiled()
    st = {**STUDY1, "seed": 99, "rollouts": 5}
    r2 = sweep(st, out=base / "other", compile_cache=cache)
    cc2 = r2.manifest["runs"][-1]["compile_cache"]
    assert (cc2["hits"], cc2["misses"], cc2["writes"]) == (2, 0, 0)
    assert len(entries(cache)) == 2
    assert not r2.rollouts["p_m"].isin(r1.rollouts["p_m"]).any()  # really another seed


def test_loaded_programs_fly_the_same_rows(first):
    base, _, cache, r1 = first
    forget_compiled()
    r = sweep(STUDY1, out=base / "again", compile_cache=cache)
    assert r.manifest["runs"][-1]["compile_cache"]["hits"] == 2
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)


def test_no_compile_cache_writes_nothing(first, monkeypatch):
    base, cfg, _, r1 = first
    empty = base / "unused"
    monkeypatch.setenv(ENV, str(empty))
    out = base / "nocache"
    assert main(["sweep", str(cfg), "--out", str(out), "--no-progress",
                 "--no-compile-cache"]) == 0
    assert not empty.exists()
    r = qsweep.SweepResult.load(out)
    assert r.manifest["runs"][-1]["compile_cache"]["folder"] is None
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)


def test_unusable_folder_warns_and_sweeps(first):
    base, _, _, r1 = first
    blocker = base / "a-file"
    blocker.write_text("not a folder")
    with pytest.warns(RuntimeWarning, match="not usable"):
        r = sweep(STUDY1, out=base / "unusable", compile_cache=blocker / "cache")
    assert r.manifest["runs"][-1]["compile_cache"]["folder"] is None
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)


def test_corrupt_entry_warns_recompiles_and_repairs(first, tmp_path):
    base, _, cache, r1 = first
    broken = tmp_path / "cache"
    broken.mkdir()
    for name in entries(cache):
        (broken / name).write_bytes(b"\x00garbage" * 10)
    forget_compiled()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = sweep(STUDY1, out=base / "corrupt", compile_cache=broken)
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert sum("unreadable entry" in m for m in msgs) == 2, msgs
    cc = r.manifest["runs"][-1]["compile_cache"]
    assert (cc["hits"], cc["misses"], cc["writes"]) == (0, 2, 2)
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)
    # The entries were replaced by good ones (same names: same programs).
    assert entries(broken) == entries(cache)
    assert all((broken / n).stat().st_size > 1000 for n in entries(broken))


def test_runtime_seed_sampler_draws_what_sample_scenarios_draws():
    study = parse_study({**STUDY1, "seed": 123})
    idx = np.arange(8, dtype=np.int32)
    want = sample_scenarios(study, idx)
    got = _sampler(study, 8, None)(idx)
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b),
                                                    equal_nan=True), want, got)
    assert all(jax.tree.leaves(same))


def test_key_depends_on_the_program_not_the_seed(tmp_path):
    f = jax.jit(lambda s, x: x * s + 1.0)
    g = jax.jit(lambda s, x: x * s + 2.0)
    cache = DiskCache(tmp_path)
    a = f.lower(np.float32(1), np.zeros(4, np.float32))
    assert cache.key(a) == cache.key(f.lower(np.float32(5), np.ones(4, np.float32)))
    assert cache.key(a) != cache.key(f.lower(np.float32(1), np.zeros(8, np.float32)))
    assert cache.key(a) != cache.key(g.lower(np.float32(1), np.zeros(4, np.float32)))
    c1 = cache.compile(a)
    again = DiskCache(tmp_path)
    c2 = again.compile(a)
    assert (again.hits, again.misses) == (1, 0)
    x = np.arange(4, dtype=np.float32)
    np.testing.assert_array_equal(np.asarray(c1(np.float32(3), x)),
                                  np.asarray(c2(np.float32(3), x)))
    assert (cache.misses, cache.writes) == (1, 1)


def test_cached_jit_compiles_once_per_shape_and_reloads_from_disk(tmp_path):
    """The cache's entry point for any jitted function (tuning's steps): one compile per
    argument shape in a process, the program loaded from disk by the next one."""
    def f(s, x):
        return x * s + 1.0

    disk = DiskCache(tmp_path)
    step = compile_cache.cached_jit(f, disk=disk, name="f")
    x4, x8 = np.arange(4, dtype=np.float32), np.arange(8, dtype=np.float32)
    np.testing.assert_array_equal(np.asarray(step(np.float32(2), x4)), 2 * x4 + 1)
    np.testing.assert_array_equal(np.asarray(step(np.float32(3), x4)), 3 * x4 + 1)
    np.testing.assert_array_equal(np.asarray(step(np.float32(2), x8)), 2 * x8 + 1)
    assert (disk.misses, disk.writes, len(entries(tmp_path))) == (2, 2, 2)
    forget_compiled()  # as a fresh process
    again = DiskCache(tmp_path)
    step2 = compile_cache.cached_jit(f, disk=again, name="f")
    np.testing.assert_array_equal(np.asarray(step2(np.float32(5), x8)), 5 * x8 + 1)
    assert (again.hits, again.misses) == (1, 0)
