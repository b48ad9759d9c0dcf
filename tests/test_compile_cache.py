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


def entries(folder, suffix="xla"):
    return sorted(p.name for p in folder.glob(f"*.{suffix}")) if folder.is_dir() else []


def copied(cache, folder, index=True):
    """A copy of the cache folder (its index entries too, with `index`)."""
    folder.mkdir()
    for name in entries(cache) + (entries(cache, "idx") if index else []):
        (folder / name).write_bytes((cache / name).read_bytes())
    return folder


def counts(result):
    cc = result.manifest["runs"][-1]["compile_cache"]
    return cc["hits"], cc["misses"], cc["writes"], cc["lowered"]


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
    assert cc["lowered"] == 2
    assert len(entries(cache)) == 2 and len(entries(cache, "idx")) == 2
    # Another seed and another size in a fresh start: both programs load by their
    # fingerprints, without lowering, and nothing is written.
    forget_compiled()
    st = {**STUDY1, "seed": 99, "rollouts": 5}
    r2 = sweep(st, out=base / "other", compile_cache=cache)
    assert counts(r2) == (2, 0, 0, 0)
    assert len(entries(cache)) == 2 and len(entries(cache, "idx")) == 2
    assert not r2.rollouts["p_m"].isin(r1.rollouts["p_m"]).any()  # really another seed


def test_loaded_programs_fly_the_same_rows(first):
    base, _, cache, r1 = first
    forget_compiled()
    r = sweep(STUDY1, out=base / "again", compile_cache=cache)
    assert counts(r) == (2, 0, 0, 0)  # found by fingerprint, not lowered
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)


def test_changed_sources_lower_and_find_the_same_programs(first, tmp_path, monkeypatch):
    """Another qbjax source (here: its digest) misses the index: the programs are lowered,
    found by their StableHLO text, flown to the same rows, and indexed anew."""
    base, _, cache, r1 = first
    mine = copied(cache, tmp_path / "cache")
    monkeypatch.setattr(compile_cache, "qbjax_sources", lambda: "another source")
    forget_compiled()
    r = sweep(STUDY1, out=base / "changed", compile_cache=mine)
    assert counts(r) == (2, 0, 0, 2)
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)
    assert entries(mine) == entries(cache) and len(entries(mine, "idx")) == 4


def test_changed_setting_misses_the_fingerprint(first, tmp_path):
    """A static setting of the rollout (a constant of its program) changes its fingerprint:
    the rollout is compiled, not loaded under the old fingerprint; the sampler, which does
    not see it, is found by its StableHLO text."""
    base, _, cache, r1 = first
    forget_compiled()
    st = copy.deepcopy(STUDY1)
    st["sim"] = {**st["sim"], "tilt_crash": 30.0}
    r = sweep(st, out=base / "setting", compile_cache=copied(cache, tmp_path / "cache"))
    assert counts(r) == (1, 1, 1, 2)


def test_corrupt_index_entry_warns_and_lowers(first, tmp_path):
    base, _, cache, r1 = first
    mine = copied(cache, tmp_path / "cache", index=False)
    for name in entries(cache, "idx"):
        (mine / name).write_bytes(b"\x00garbage")
    forget_compiled()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = sweep(STUDY1, out=base / "badindex", compile_cache=mine)
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert sum("unreadable entry" in m and "lowering" in m for m in msgs) == 2, msgs
    assert counts(r) == (2, 0, 0, 2)
    pd.testing.assert_frame_equal(r.rollouts, r1.rollouts)
    assert entries(mine, "idx") == entries(cache, "idx")  # rewritten, readable again
    forget_compiled()
    assert counts(sweep(STUDY1, out=base / "badindex2", compile_cache=mine)) == (2, 0, 0, 0)


def test_user_sources_follow_the_user_code(tmp_path, monkeypatch):
    """A controller of the user's own is in the fingerprint through its source: editing
    its package changes it; code without a source file gives no fingerprint at all."""
    import sys
    import types

    pkg = tmp_path / "mylabx"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "law.py").write_text("K = 1.0\n")
    (pkg / "helper.py").write_text("H = 2.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import importlib

    importlib.import_module("mylabx.law")
    importlib.import_module("mylabx.helper")
    try:
        a = compile_cache.fingerprint("x", user="mylabx.law")
        assert a is not None and a == compile_cache.fingerprint("x", user="mylabx.law")
        assert a != compile_cache.fingerprint("y", user="mylabx.law")
        (pkg / "helper.py").write_text("H = 3.0\n")  # another module of the package
        b = compile_cache.fingerprint("x", user="mylabx.law")
        assert b != a
        (pkg / "law.py").write_text("K = 1.5\n")
        assert compile_cache.fingerprint("x", user="mylabx.law") not in (a, b)
        monkeypatch.setitem(sys.modules, "nofile", types.ModuleType("nofile"))
        assert compile_cache.fingerprint("x", user="nofile") is None
        assert compile_cache.fingerprint("x", user="__main__") is None
    finally:
        for name in ("mylabx", "mylabx.law", "mylabx.helper"):
            sys.modules.pop(name, None)


def test_fingerprint_follows_the_environment(monkeypatch):
    import os

    a = compile_cache.fingerprint("x")
    flags = os.environ.get("XLA_FLAGS", "")
    monkeypatch.setenv("XLA_FLAGS", flags + " --xla_cpu_enable_fast_math=true")
    assert compile_cache.fingerprint("x") != a
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert compile_cache.fingerprint("x") == a
    assert compile_cache.signature(np.zeros(3, np.float32)) != compile_cache.signature(
        np.zeros(4, np.float32))
    assert compile_cache.signature(np.zeros(3, np.float32)) != compile_cache.signature(
        np.zeros(3, np.float64))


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
