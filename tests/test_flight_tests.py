"""The flight-test tables (Tables 4-1..4-3, 5-1..5-3) as shipped data, and the window rule."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from qbjax.calibrate.flight_tests import (
    constant_windows,
    data_path,
    load_flight_tests,
    window_class,
)
from qbjax.core.reference import WINDOW_NAMES, Square, reference_window_stats

THESIS = Path("/work/shared/seed/000_ab07d3588927a594.txt")

# The tables' rows as the PDF extraction of the thesis prints them (tab separated), in the
# order they appear; the test reads them with its own parser, independent of the CSV.
RAW = {
    "4-1": """Ref\tMean\t0\t0\t-0.7500\t-1.500\t-0.7500\t-0.5375
FLC\tMean\t-0.0252\t-0.0485\t-0.6755\t-1.5670\t-0.8386\t-0.5768
\tVariance\t-0.000295\t0.0041\t0.1644\t0.0115\t0.1800\t0.4086
SMC\tMean\t0.0196\t-0.000783\t-0.7581\t-1.4975\t-0.7772\t-0.5433
\tVariance\t0.000131\t0.000630\t0.1857\t0.000184\t0.1784\t0.3834
BSC\tMean\t-0.0823\t-0.0462\t-0.6946\t-1.5085\t-0.7742\t-0.5602
\tVariance\t0.0020\t0.0017\t0.2029\t0.0034\t0.2280\t0.3851""",
    "4-2": """Ref\tMean\t0\t0.7500\t1.5000\t0.7500\t0\t0.5375
FLC\tMean\t-0.1112\t0.7372\t1.5132\t0.6984\t0.6984\t0.5444
\tVariance\t0.0023\t0.2293\t0.0100\t0.1414\t0.0048\t0.3958
SMC\tMean\t-0.0020\t0.7474\t1.4994\t0.7566\t0.7566\t0.5345
\tVariance\t0.000193\t0.1937\t0.000336\t0.1797\t0.000897\t0.3871
BSC\tMean\t0.0023\t0.7397\t1.5164\t0.7629\t0.7629\t0.5562
\tVariance\t0.000381\t0.1538\t0.0014\t0.1682\t0.0011\t0.3805""",
    "4-3": """Ref\tMean\t0.4000\t0.4000\t0.4000\t0.4000\t0.4000\t0.3679
FLC\tMean\t0.3588\t0.3933\t0.3958\t0.3970\t0.3932\t0.3509
\tVariance\t0.0196\t0.0000376\t0.000141\t0.0000605\t0.0000972\t0.0152
SMC\tMean\t0.3599\t0.4015\t0.3969\t0.4001\t0.3945\t0.3408
\tVariance\t0.0202\t0.0000245\t0.0000416\t0.0000266\t0.0000414\t0.0191
BSC\tMean\t0.3333\t0.3790\t0.3878\t0.3915\t0.3890\t0.3361
\tVariance\t0.0155\t0.0000599\t0.0000529\t0.0000719\t0.000164\t0.0157""",
    "5-1": """Ref\tMean\t0\t0\t-0.7500\t-1.500\t-0.7500\t-0.5484
PFTC\tMean\t-0.0505\t-0.0135\t-0.7275\t-1.4939\t-0.7609\t-0.5418
\tVariance\t0.000496\t0.000328\t0.1878\t0.000306\t0.1836\t0.3702
AFTC\tMean\t0.0026\t-0.0128\t-0.7393\t-1.5035\t-0.7518\t-0.5510
\tVariance\t0.000172\t0.000183\t0.1951\t0.000531\t0.1939\t0.3843""",
    "5-2": """Ref\tMean\t0\t0.7500\t1.5000\t0.7500\t0\t0.5484
PFTC\tMean\t-0.0157\t0.7538\t1.4981\t0.7631\t0.7631\t0.5401
\tVariance\t0.0000428\t0.1877\t0.000722\t0.1851\t0.000358\t0.3890
AFTC\tMean\t-0.0486\t0.7238\t1.4993\t0.7638\t0.7638\t0.5384
\tVariance\t0.000621\t0.1911\t0.0011\t0.1895\t0.000387\t0.3936""",
    "5-3": """Ref\tMean\t0.5000\t0.5000\t0.5000\t0.5000\t0.5000\t0.4672
PFTC\tMean\t0.4221\t0.4802\t0.4926\t0.4953\t0.4942\t0.4190
\tVariance\t0.0316\t0.000189\t0.0000657\t0.000351\t0.0000451\t0.0288
AFTC\tMean\t0.3971\t0.4903\t0.4962\t0.4979\t0.4970\t0.4252
\tVariance\t0.0424\t0.000162\t0.0000943\t0.0000858\t0.0000546\t0.0286""",
}


def _parse_raw(text: str) -> dict[tuple[str, str], list[float]]:
    """{(controller, stat): six numbers} from the raw rows (a Variance row follows its
    controller's Mean row)."""
    out, ctrl = {}, None
    for line in text.splitlines():
        name, stat, *nums = line.split("\t")
        ctrl = name.lower() if name else ctrl
        assert len(nums) == 6
        out[(ctrl, stat.lower())] = [float(v) for v in nums]
    return out


@pytest.fixture(scope="module")
def ft():
    return load_flight_tests()


def test_shipped_file_is_package_data():
    p = data_path()
    assert p.is_file() and p.parent.name == "data" and p.parent.parent.name == "qbjax"


def test_every_entry_matches_the_raw_rows(ft):
    n = 0
    for table, text in RAW.items():
        for (ctrl, stat), nums in _parse_raw(text).items():
            for w, v in zip(WINDOW_NAMES, nums, strict=True):
                got = ft.get(ctrl, ft.axis[ft.mask(table=table)][0], w, stat,
                             usable_only=False, table=table)
                assert got == v, (table, ctrl, stat, w)
                m = ft.mask(table=table, controller=ctrl, window=w, stat=stat)
                assert m.sum() == 1
                n += 1
    assert n == len(ft) == 216  # 6 tables x 6 windows: 3 ref + 15 x 2 controller rows


@pytest.mark.skipif(not THESIS.is_file(), reason="thesis text not present")
def test_raw_rows_are_the_thesis_text_in_order():
    lines = THESIS.read_text().splitlines()
    for table, text in RAW.items():
        cap = [i for i, ln in enumerate(lines) if re.match(rf"^Table {table}\.? The comparison",
                                                           ln)]
        assert cap, table
        body = text.splitlines()
        starts = [i for i in range(len(lines)) if lines[i : i + len(body)] == body]
        assert len(starts) == 1, table
        # Each table lies within 20 lines of its caption's body occurrence (the extraction
        # puts Table 4-1's caption below its table, the others above).
        assert min(abs(starts[0] - c) for c in cap) < 20, table


def test_flags_are_the_impossible_and_the_copied_entries(ft):
    bad = ~ft.usable
    flagged = {(ft.table[i], ft.controller[i], ft.window[i], ft.stat[i]) for i in
               np.flatnonzero(bad)}
    assert flagged == {
        ("4-1", "flc", "5-15", "variance"),
        ("4-2", "flc", "60-75", "mean"), ("4-2", "smc", "60-75", "mean"),
        ("4-2", "bsc", "60-75", "mean"), ("5-2", "pftc", "60-75", "mean"),
        ("5-2", "aftc", "60-75", "mean"),
    }
    assert all(r for r in ft.reason[bad]) and not any(r for r in ft.reason[~bad])
    # Independent checks of the rule behind each flag, from the raw rows.
    for table, text in RAW.items():
        rows = _parse_raw(text)
        for (ctrl, stat), nums in rows.items():
            if stat == "variance":
                for w, v in zip(WINDOW_NAMES, nums, strict=True):
                    assert (v < 0) == (not ft.usable[ft.mask(table=table, controller=ctrl,
                                                             window=w, stat=stat)][0])
            elif ctrl != "ref" and table in ("4-2", "5-2"):
                assert nums[4] == nums[3]  # 60-75 repeats 45-60 ...
                ref = rows[("ref", "mean")]
                assert ref[4] == 0.0 and ref[3] == 0.75  # ... where the reference is 0
    assert np.isnan(ft.get("flc", "x", "5-15", "variance"))
    assert np.isnan(ft.offset("smc", "y", "60-75"))
    # The variance of the copied-mean window stays usable (small: a vehicle near y = 0).
    assert ft.get("smc", "y", "60-75", "variance") == 0.000897


def test_scatter_and_offset(ft):
    assert ft.scatter("smc", "x", "5-15") == pytest.approx(np.sqrt(0.000131))
    assert ft.offset("smc", "x", "5-15") == pytest.approx(0.0196)
    assert ft.offset("aftc", "z", "15-30") == pytest.approx(0.4903 - 0.5)
    with pytest.raises(KeyError):
        ft.get("smc", "x", "5-16", "mean")


def test_reference_rows_match_the_reconstructed_square(ft):
    for alt, tabs in ((0.4, ("4-1", "4-2", "4-3")), (0.5, ("5-1", "5-2", "5-3"))):
        means, _ = reference_window_stats(Square(altitude=alt), 0.005)
        for tab in tabs:
            ax = "xyz".index(ft.axis[ft.mask(table=tab)][0])
            for k, w in enumerate(WINDOW_NAMES[:-1]):
                ref = ft.get("ref", "xyz"[ax], w, "mean", table=tab)
                assert abs(means[k, ax] - ref) < 2e-4, (tab, w)
            assert set(ft.altitude[ft.mask(table=tab)].tolist()) == {alt}


def test_window_rule():
    assert constant_windows("x") == ("5-15", "15-30")
    assert constant_windows("y") == ("5-15",)
    assert constant_windows("z") == ("15-30", "30-45", "45-60", "60-75")
    assert window_class("x", "45-60") == "after_corner"
    assert [window_class("y", w) for w in ("30-45", "60-75")] == ["after_corner"] * 2
    assert window_class("z", "5-15") == "takeoff"
    assert [window_class("x", w) for w in ("30-45", "60-75")] == ["ramp"] * 2
    assert window_class("y", "overall") == "overall"
    # Chapter 5: the window of the fault's onset (20 s) holds its transient.
    assert window_class("z", "15-30", fault_onset=20.0) == "fault"
    assert constant_windows("z", fault_onset=20.0) == ("30-45", "45-60", "60-75")
    assert constant_windows("x", fault_onset=20.0) == ("5-15",)
    # Moving the take-off earlier makes z's first window constant: the rule reads the square.
    early = Square(takeoff=(0.5, 3.0))
    assert window_class("z", "5-15", early) == "constant"


def test_malformed_files_are_refused(tmp_path):
    text = data_path().read_text().splitlines()
    cases = {
        "negative": [text[0], "4-1,0.4,flc,x,5-15,variance,-0.001,true,\"\""],
        "no_reason": [text[0], "4-1,0.4,flc,x,5-15,variance,0.001,false,\"\""],
        "window": [text[0], "4-1,0.4,flc,x,5-16,mean,0.001,true,\"\""],
        "axis": [text[0], "4-1,0.4,flc,y,5-15,mean,0.001,true,\"\""],
        "repeat": [text[0], text[1], text[1]],
        "columns": ["table,controller", "4-1,flc"],
    }
    for name, lines in cases.items():
        p = tmp_path / f"{name}.csv"
        p.write_text("\n".join(lines) + "\n")
        with pytest.raises(ValueError, match=str(p)):
            load_flight_tests(p)


def test_frame_round_trip(ft):
    df = ft.to_frame()
    assert len(df) == len(ft) and list(df.columns)[:2] == ["table", "altitude"]
    assert df.loc[~df.usable].shape[0] == 6
