"""The report's pages: `Writer` collects figures, tables and notes in a staging folder, and
`write_pages` writes report.md, the self-contained report.html and report.json from them.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

from qbjax import atomic
from qbjax.report import tables as T
from qbjax.report.figures.style import NothingToDraw, png_bytes, save


class Writer:
    """Collects the report's files, captions and notes in a staging folder."""

    def __init__(self, root: Path, formats: Sequence[str]):
        self.root = root
        self.formats = tuple(formats)
        self.files: list[str] = []
        self.figures: dict[str, str] = {}
        self.tables: dict[str, str] = {}
        self.table_md: dict[str, str] = {}
        self.table_html: dict[str, str] = {}
        self.notes: dict[str, str] = {}
        self.png: dict[str, bytes] = {}
        self.order: list[tuple[str, str]] = []  # ("figure" | "table" | "note", name)

    def _rel(self, p: Path) -> str:
        return str(p.relative_to(self.root))

    def figure(self, name: str, caption: str, make) -> None:
        """Draw a figure (``make()`` returns it) or note why it could not be drawn."""
        try:
            fig = make()
        except NothingToDraw as exc:
            self.note(name, str(exc))
            return
        if "png" not in self.formats:  # the page embeds a PNG even when none is written
            self.png[name] = png_bytes(fig)
        paths = save(fig, self.root / "figures" / name, self.formats)
        self.files += [self._rel(p) for p in paths]
        self.figures[name] = caption
        self.order.append(("figure", name))

    def table(self, name: str, caption: str, display: pd.DataFrame,
              numeric: pd.DataFrame | None = None, latex: bool = True, sig: int = 4,
              sparse: bool = False, show: bool = True) -> None:
        """Write a table as Markdown, LaTeX and CSV (`numeric` at full precision, else the
        display table itself); `show` puts it on the page (else the page links it)."""
        d = self.root / "tables"
        d.mkdir(parents=True, exist_ok=True)
        md = T.to_markdown(display, sig=sig, sparse=sparse, number=T.fmt_sig)
        (d / f"{name}.md").write_text(f"**{caption}**\n\n{md}")
        self.files.append(f"tables/{name}.md")
        if latex:
            tex = T.to_latex(display, sig=sig, caption=caption, label=f"tab:{name}",
                             small=display.shape[1] > 7, number=T.fmt_sig)
            (d / f"{name}.tex").write_text(tex)
            self.files.append(f"tables/{name}.tex")
        csv = numeric if numeric is not None else display
        index = not isinstance(csv.index, pd.RangeIndex)
        csv.to_csv(d / f"{name}.csv", index=index, float_format="%.17g")
        self.files.append(f"tables/{name}.csv")
        self.tables[name] = caption
        self.table_md[name] = md
        self.table_html[name] = _html_table(display, sig)
        self.order.append(("table" if show else "link", name))

    def data(self, name: str, df: pd.DataFrame) -> None:
        """A CSV of the data behind a figure, not shown on the page (9 significant figures:
        beyond the float32 trajectories, a third the size of full precision)."""
        d = self.root / "tables"
        d.mkdir(parents=True, exist_ok=True)
        df.to_csv(d / f"{name}.csv", index=False, float_format="%.9g")
        self.files.append(f"tables/{name}.csv")

    def note(self, name: str, reason: str) -> None:
        self.notes[name] = reason
        self.order.append(("note", name))


def _html_table(df: pd.DataFrame, sig: int) -> str:
    shown = df.copy()
    for c in shown.columns:
        shown[c] = [T.format_cell(v, sig, T.fmt_sig) for v in shown[c]]
    if not isinstance(shown.index, pd.RangeIndex):
        shown = shown.reset_index()  # index labels as plain columns: one header row
    return shown.to_html(escape=True, border=0, classes="tbl", na_rep="–", index=False)


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;max-width:60rem;
margin:2rem auto;padding:0 1rem;color:#222;line-height:1.45}
h1{font-size:1.5rem}h2{font-size:1.2rem;margin-top:2rem;border-bottom:1px solid #ddd}
figure{margin:1.2rem 0}figure img{max-width:100%;height:auto}
figcaption{font-size:.9rem;color:#444}
table.tbl{border-collapse:collapse;font-size:.82rem;margin:.6rem 0 1.2rem}
table.tbl th,table.tbl td{padding:.2rem .5rem;text-align:right;border:0}
table.tbl thead th{border-bottom:1.5px solid #333}table.tbl tbody tr:last-child td,
table.tbl tbody tr:last-child th{border-bottom:1.5px solid #333}
table.tbl tbody th,table.tbl td:first-child,table.tbl th:first-child{text-align:left}
.caption{font-size:.9rem;font-weight:600;margin-bottom:0}
.note{background:#f6f6f6;border-left:3px solid #bbb;padding:.4rem .8rem;font-size:.9rem}
pre{background:#f6f6f6;padding:.7rem;overflow-x:auto;font-size:.78rem}
"""


FIGURE_TITLES = {
    "error_envelope": "Position-error envelope", "error_envelope_onset":
    "Position-error envelope, aligned on the fault onset",
    "rmse_distribution": "RMSE distribution", "success_overall": "Success and tracking error",
    "success_vs_magnitude": "Success rate against fault magnitude",
    "success_heatmap": "Success over fault magnitude × onset",
    "sensitivity": "Sensitivity to the uncertain factors", "fdd_delay": "Fault detection delay",
    "tuning_history": "Tuning history", "before_after": "Before and after tuning",
}


def _manifest_brief(m: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("study", "created", "config_hash", "scenario_hash", "seed",
            "rollouts_per_controller", "commit", "versions", "devices", "throughput")
    return {k: m[k] for k in keys if k in m}


def write_pages(w: Writer, meta: Mapping[str, Any], kind: str) -> None:
    root = w.root
    created = datetime.now(UTC).isoformat(timespec="seconds")
    cmd = f"qbjax report {meta['source']}"
    # Markdown.
    md = [f"# {meta['title']}", "", meta["lead"], "",
          f"Made by `{cmd}` on {created}.", ""]
    notes = [(n, r) for (k, n) in w.order if k == "note" for r in [w.notes[n]]]
    for k, name in w.order:
        if k == "figure":
            md += [f"## {FIGURE_TITLES.get(name, name)}", "",
                   f"![{FIGURE_TITLES.get(name, name)}](figures/{name}.png)", "",
                   w.figures[name], ""]
        elif k == "table":
            md += [f"### Table: {name}", "", f"**{w.tables[name]}**", "", w.table_md[name],
                   f"Files: [md](tables/{name}.md), [tex](tables/{name}.tex), "
                   f"[csv](tables/{name}.csv)", ""]
    links = [n for k, n in w.order if k == "link"]
    if links:
        md += ["## More tables", ""] + [
            f"- {w.tables[n]}: [md](tables/{n}.md), [tex](tables/{n}.tex), "
            f"[csv](tables/{n}.csv)" for n in links] + [""]
    if notes:
        md += ["## Left out", ""] + [f"- **{n}**: {r}" for n, r in notes] + [""]
    if meta.get("config_text"):
        md += ["## Config", "", "```yaml", meta["config_text"].rstrip(), "```", ""]
    if meta.get("manifest"):
        md += ["## Manifest (excerpt)", "", "```json",
               json.dumps(_manifest_brief(meta["manifest"]), indent=2, default=str), "```", ""]
    if "png" not in w.formats:
        md = [x.replace(".png)", f".{w.formats[0]})") for x in md]
    (root / "report.md").write_text("\n".join(md))

    # HTML.
    esc = html.escape
    body = [f"<h1>{esc(meta['title'])}</h1>", f"<p>{esc(meta['lead'])}</p>",
            f"<p><small>Made by <code>{esc(cmd)}</code> on {esc(created)}.</small></p>"]
    for k, name in w.order:
        if k == "figure":
            png = root / "figures" / f"{name}.png"
            data = png.read_bytes() if png.is_file() else w.png[name]
            src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
            body += [f"<h2>{esc(FIGURE_TITLES.get(name, name))}</h2>",
                     f'<figure><img alt="{esc(name)}" src="{src}">'
                     f"<figcaption>{esc(w.figures[name])}</figcaption></figure>"]
        elif k == "table":
            body += [f'<p class="caption">{esc(w.tables[name])}</p>', w.table_html[name]]
    if links:
        body.append("<h2>More tables</h2>")
        body += [f"<details><summary>{esc(w.tables[n])}</summary>{w.table_html[n]}</details>"
                 for n in links]
    if notes:
        body.append("<h2>Left out</h2>")
        body += [f'<p class="note"><b>{esc(n)}</b>: {esc(r)}</p>' for n, r in notes]
    if meta.get("config_text"):
        body += ["<h2>Config</h2>", f"<pre>{esc(meta['config_text'])}</pre>"]
    if meta.get("manifest"):
        body += ["<h2>Manifest</h2>", "<details><summary>manifest.json</summary>"
                 f"<pre>{esc(json.dumps(meta['manifest'], indent=2, default=str))}</pre>"
                 "</details>"]
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(meta['title'])}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
    (root / "report.html").write_text(page)
    w.files += ["report.md", "report.html", "report.json"]
    index = {"kind": kind, "study": meta["study"], "source": meta["source"],
             "created": created, "formats": list(w.formats),
             "figures": w.figures, "tables": w.tables, "notes": w.notes,
             "files": sorted(w.files)}
    atomic.write_json(index, root / "report.json")
