"""The look of every figure: the line style of one flight's plots (`STYLE`), the print style of a
report's (`REPORT_STYLE`: 8-9 pt at a 6.5 in text width), the Okabe-Ito colour-blind-safe
palette with one fixed colour per controller (`controller_color`), and how a report figure is
written (`save`, `png_bytes`) or left out (`NothingToDraw`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402

STYLE = {
    "figure.dpi": 110,
    "savefig.dpi": 150,
    "font.size": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.frameon": False,
    "lines.linewidth": 1.2,
}


REF_STYLE = {"color": "k", "linestyle": "--", "linewidth": 1.0, "label": "reference"}


REPORT_STYLE = {
    **STYLE,
    "figure.dpi": 100,
    "savefig.dpi": 160,
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.titleweight": "bold",
    "pdf.fonttype": 42,  # TrueType in PDFs: editable text, accepted by journals
    "ps.fonttype": 42,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.03,
}
"""`qbjax.report.figures.flight.STYLE` with print sizes: 8-9 pt at a 6.5 in text width."""


WIDTH = 6.5
"""Full text width of a page [in]."""


OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#D55E00", "#56B4E9", "#000000",
             "#F0E442")


CONTROLLER_COLORS = {"smc": "#0072B2", "flc": "#E69F00", "bsc": "#009E73",
                     "pftc": "#CC79A7", "aftc": "#D55E00", "aftc_oracle": "#56B4E9",
                     "flc_att": "#000000"}


FAULT_COLOR = "#C0392B"


SUCCESS_CMAP = LinearSegmentedColormap.from_list(
    "success", ["#B2182B", "#F4A582", "#F7F7F7", "#92C5DE", "#2166AC"])
"""Diverging red (failure) to blue (success), readable in grey scale and by the colour-blind."""


class NothingToDraw(Exception):  # noqa: N818 - the reason is the message, not an error
    """The data hold nothing this figure could show; the message says why."""


def controller_color(label: str, labels: Sequence[str]) -> str:
    """The colour of a controller: fixed for the thesis' controllers, else by position."""
    name = label.lower()
    if name in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[name]
    used = {CONTROLLER_COLORS[x.lower()] for x in labels if x.lower() in CONTROLLER_COLORS}
    free = [c for c in OKABE_ITO if c not in used]
    return free[list(labels).index(label) % len(free)]


def save(fig, path: str | Path, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Write `fig` as ``path.<format>`` for each format and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = []
    with plt.rc_context(REPORT_STYLE):
        for ext in formats:
            p = path.with_suffix("." + ext)
            fig.savefig(p, metadata={"Creator": "qbjax report"} if ext == "pdf" else None)
            out.append(p)
    plt.close(fig)
    return out


def png_bytes(fig) -> bytes:
    """`fig` as PNG bytes (for a page that embeds it), leaving the figure open."""
    import io as _io

    buf = _io.BytesIO()
    with plt.rc_context(REPORT_STYLE):
        fig.savefig(buf, format="png")
    return buf.getvalue()
