"""Inline SVG plots of the last cycles: mean time per phase, and pose error per cycle.

Both take the journal's ``history`` rows (newest first) and return an ``<svg>`` element as
text; every label is escaped. No plotting library: a bar chart and a line chart are a few
rectangles and a polyline.
"""

from __future__ import annotations

from html import escape
from typing import Any

W, H, PAD = 420, 180, 34


def phase_bars(rows: list[dict[str, Any]]) -> str:
    """Mean seconds per state over the cycles in ``rows`` (horizontal bars)."""
    sums: dict[str, list[float]] = {}
    for r in rows:
        for state, s in (r.get("durations_s") or {}).items():
            if isinstance(s, int | float):
                sums.setdefault(state, []).append(float(s))
    if not sums:
        return _empty("time per phase: no finished cycle yet")
    means = [(k, sum(v) / len(v)) for k, v in sums.items()]
    top = max(m for _, m in means) or 1.0
    bar_h = max(8, (H - 2 * 10) // len(means) - 4)
    out = [_open(10 + len(means) * (bar_h + 4) + 10)]
    for i, (state, m) in enumerate(means):
        y = 10 + i * (bar_h + 4)
        w = (W - 150) * m / top
        out.append(f'<text x="4" y="{y + bar_h - 2}" font-size="11">{escape(state)}</text>'
                   f'<rect class="bar" x="90" y="{y}" width="{w:.1f}" height="{bar_h}" '
                   f'fill="#4a8"/><text x="{94 + w:.1f}" y="{y + bar_h - 2}" '
                   f'font-size="11">{m:.2f} s</text>')
    out.append("</svg>")
    return "".join(out)


def error_line(rows: list[dict[str, Any]], key: str = "placement_error_mm") -> str:
    """``key`` (mm) of each cycle that has it, oldest to newest (a polyline with points)."""
    pts = [(r["cycle"], float(r[key])) for r in reversed(rows)
           if isinstance(r.get(key), int | float)]
    if not pts:
        return _empty(f"{key}: no cycle has one yet")
    top = max(v for _, v in pts) or 1.0
    n = len(pts)
    xy = [(PAD + (W - 2 * PAD) * (i / max(1, n - 1)), H - PAD - (H - 2 * PAD) * v / top)
          for i, (_, v) in enumerate(pts)]
    out = [_open(H), f'<text x="4" y="14" font-size="11">{escape(key)}, max {top:.2f}'
           f'</text><line x1="{PAD}" y1="{H - PAD}" x2="{W - PAD}" y2="{H - PAD}" '
           'stroke="#888"/>',
           '<polyline fill="none" stroke="#36c" stroke-width="2" points="'
           + " ".join(f"{x:.1f},{y:.1f}" for x, y in xy) + '"/>']
    for (x, y), (cycle, v) in zip(xy, pts, strict=True):
        out.append(f'<circle class="pt" cx="{x:.1f}" cy="{y:.1f}" r="3" fill="#36c">'
                   f"<title>cycle {cycle}: {v:.3f}</title></circle>")
    out.append(f'<text x="{PAD}" y="{H - 12}" font-size="11">cycle {pts[0][0]}</text>'
               f'<text x="{W - PAD - 60}" y="{H - 12}" font-size="11">cycle {pts[-1][0]}'
               "</text></svg>")
    return "".join(out)


def _open(h: int) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{h}" '
            f'viewBox="0 0 {W} {h}">')


def _empty(text: str) -> str:
    return _open(30) + f'<text x="4" y="18" font-size="12">{escape(text)}</text></svg>'
