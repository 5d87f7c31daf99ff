"""Plain-text summary tables (one per run): fixed-width columns, readable in a terminal and a log."""

from __future__ import annotations

import math

__all__ = ["format_table"]


def _fmt(v, digits: int) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 10 ** (-digits)):
            return f"{v:.{digits}g}"
        return f"{v:.{digits}f}"
    return str(v)


def format_table(rows: list[dict], columns: list[tuple[str, str]] | None = None, digits: int = 3,
                 title: str | None = None) -> str:
    """Format ``rows`` (dicts) as an aligned text table.

    Parameters
    ----------
    rows : one dict per row
    columns : ``(key, header)`` pairs in display order (default: the keys of the first row)
    digits : decimals for floats
    title : optional line above the table

    Returns
    -------
    The table as a string (no trailing newline). Missing values show as ``-``.
    """
    if columns is None:
        columns = [(k, k) for k in (rows[0] if rows else {})]
    cells = [[_fmt(r.get(k), digits) for k, _ in columns] for r in rows]
    heads = [h for _, h in columns]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(heads)]
    first_left = [True] + [False] * (len(heads) - 1)

    def line(vals):
        return "  ".join(v.ljust(w) if left else v.rjust(w) for v, w, left in zip(vals, widths, first_left))

    out = []
    if title:
        out.append(title)
    out.append(line(heads))
    out.append("  ".join("-" * w for w in widths))
    out.extend(line(c) for c in cells)
    return "\n".join(out)
