"""Read a ``.rrd`` back: which entities and timelines it holds, and the views of its blueprint."""

from __future__ import annotations

from pathlib import Path

from bslam.errors import FileFormatError

__all__ = ["recording_contents"]


def recording_contents(path) -> dict:
    """Summarise a recording.

    Returns
    -------
    dict with ``entities`` ({entity path without leading '/': sorted timeline names}),
    ``rows`` ({entity: number of rows}), ``views`` (list of {kind, name, origin}) of the default
    blueprint, and ``recording_id``.
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise FileFormatError("recording not found", path)
    try:
        reader = RrdReader(str(path))
        recs = reader.recordings()
        bps = reader.blueprints()
    except Exception as e:  # rerun raises plain exceptions for broken files
        raise FileFormatError(f"not a readable Rerun recording ({e})", path) from None
    ents: dict[str, set] = {}
    rows: dict[str, int] = {}
    for ch in reader.stream():
        e = ch.entity_path.lstrip("/")
        ents.setdefault(e, set()).update(ch.timeline_names)
        rows[e] = rows.get(e, 0) + int(ch.num_rows)
    views = []
    for bp in bps:
        for ch in reader.store(store=bp).stream():
            if not ch.entity_path.startswith("/view/") or ch.entity_path.endswith("ViewContents"):
                continue
            rb = ch.to_record_batch()
            names = rb.schema.names
            if "ViewBlueprint:class_identifier" not in names:
                continue
            col = {n: rb.column(n).to_pylist() for n in names if n.startswith("ViewBlueprint:")}
            for i in range(rb.num_rows):
                views.append({"kind": _cell(col, "class_identifier", i), "name": _cell(col, "display_name", i),
                              "origin": _cell(col, "space_origin", i)})
    return {"entities": {k: sorted(v) for k, v in ents.items()}, "rows": rows, "views": views,
            "recording_id": recs[0].recording_id if recs else None}


def _cell(col: dict, key: str, i: int):
    v = col.get(f"ViewBlueprint:{key}")
    if v is None:
        return None
    v = v[i]
    return v[0] if isinstance(v, list) and v else v
