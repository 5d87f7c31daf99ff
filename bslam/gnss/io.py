"""GNSS file formats: bslam CSV (ENU + covariance + lat/lon/alt), NMEA 0183 (GGA, RMC, GST) and GPX.

CSV (``write_gnss_csv`` / ``read_gnss_csv``)
    Comment lines start with ``#``; one of them records the ENU origin as
    ``# origin lat_deg=... lon_deg=... alt_m=...``. The header row names the columns::

        t_s,e_m,n_m,u_m,cov_ee,cov_en,cov_eu,cov_nn,cov_nu,cov_uu,lat_deg,lon_deg,alt_m,t_valid_s,quality,num_sats

    Reading needs ``t_s`` and either ``e_m,n_m,u_m`` or ``lat_deg,lon_deg,alt_m`` (converted to ENU
    at the origin: the one given, else the file's, else :data:`~bslam.gnss.fixes.DEFAULT_ORIGIN` -
    the origin ``bslam gnss`` and simulated runs use; ``meta['origin_source']`` says which, and
    :func:`describe_origin` words it for a message); the covariance columns are
    optional (default ``diag(σh², σh², σv²)`` from the ``default_sigma_*`` arguments).

NMEA 0183 (``write_nmea`` / ``read_nmea``)
    One epoch per fix: ``$GPGGA`` (time, position, quality, satellites, HDOP, altitude),
    ``$GPGST`` (1-σ of latitude, longitude and altitude [m]: carries the reported covariance
    diagonal), ``$GPRMC`` (time, date, speed [knots] and course [deg] from consecutive fixes).
    Checksum: XOR of all characters between ``$`` and ``*``, two upper-case hex digits. Altitudes
    are written as the GGA "altitude" with geoid separation 0, i.e. the ellipsoidal height
    (``h = alt + separation`` on reading). Times are UTC ``epoch + t_s``; reading returns
    ``t_s`` relative to ``epoch`` (default: the first fix's time). Without a GST sentence the
    covariance is ``(HDOP * uere_m)²`` horizontally and ``(2 HDOP uere_m)²`` vertically.

GPX 1.1 (``write_gpx``): one track segment, ``<ele>`` = ellipsoidal height, ``<time>`` UTC,
    ``<sat>``, ``<hdop>``.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_text
from bslam.gnss.fixes import DEFAULT_ORIGIN, GeodeticOrigin, GnssFixes
from bslam.gnss.geodesy import enu_to_geodetic, geodetic_to_enu

__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_EPOCH",
    "write_gnss_csv",
    "read_gnss_csv",
    "nmea_checksum",
    "format_nmea",
    "nmea_sentences",
    "write_nmea",
    "read_nmea",
    "write_gpx",
    "describe_origin",
]

CSV_COLUMNS = ("t_s", "e_m", "n_m", "u_m", "cov_ee", "cov_en", "cov_eu", "cov_nn", "cov_nu", "cov_uu",
               "lat_deg", "lon_deg", "alt_m", "t_valid_s", "quality", "num_sats")
_COV_IDX = {"cov_ee": (0, 0), "cov_en": (0, 1), "cov_eu": (0, 2), "cov_nn": (1, 1), "cov_nu": (1, 2), "cov_uu": (2, 2)}
#: Default UTC epoch of ``t_s = 0`` when writing NMEA / GPX (the paper's conference, VISIGRAPP 2019).
DEFAULT_EPOCH = _dt.datetime(2019, 2, 25, 12, 0, 0, tzinfo=_dt.UTC)
_KNOT_MPS = 1852.0 / 3600.0


# ----------------------------------------------------------------------------- CSV

def write_gnss_csv(path, fixes: GnssFixes) -> Path:
    """Write ``fixes`` as bslam GNSS CSV (atomic). Floats with 6 decimals (µm, µs) and 9 for degrees."""
    lat, lon, alt = enu_to_geodetic(fixes.enu, fixes.origin)
    o = fixes.origin
    lines = [
        "# bslam gnss csv v1: positions in local ENU [m] at the origin below (WGS84), covariance [m^2]",
        f"# origin lat_deg={o.lat_deg:.10f} lon_deg={o.lon_deg:.10f} alt_m={o.alt_m:.4f}",
        ",".join(CSV_COLUMNS),
    ]
    c = fixes.cov
    for i in range(len(fixes)):
        row = [f"{fixes.t_s[i]:.6f}"] + [f"{v:.6f}" for v in fixes.enu[i]]
        row += [f"{c[i, a, b]:.9g}" for a, b in _COV_IDX.values()]
        row += [f"{lat[i]:.10f}", f"{lon[i]:.10f}", f"{alt[i]:.4f}", f"{fixes.t_valid_s[i]:.6f}",
                str(int(fixes.quality[i])), str(int(fixes.num_sats[i]))]
        lines.append(",".join(row))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _parse_origin(line: str, path, lineno):
    vals = {}
    for tok in line.split()[2:]:
        k, _, v = tok.partition("=")
        try:
            vals[k] = float(v)
        except ValueError:
            raise FileFormatError(f"bad origin value {tok!r}", path, lineno) from None
    try:
        return GeodeticOrigin(vals["lat_deg"], vals["lon_deg"], vals.get("alt_m", 0.0))
    except KeyError:
        raise FileFormatError("origin line needs lat_deg= and lon_deg=", path, lineno) from None
    except InputError as e:
        raise FileFormatError(str(e), path, lineno) from None


def read_gnss_csv(path, origin: GeodeticOrigin | None = None, default_sigma_h_m: float = 1.0,
                  default_sigma_v_m: float = 2.0) -> GnssFixes:
    """Read a GNSS CSV (bslam's, or any CSV with a header naming at least ``t_s`` and ENU or lat/lon/alt).

    ``origin``: the ENU origin of the returned fixes. ENU columns are relative to the file's origin line
    (and re-expressed at ``origin`` when both are given and differ); without an origin line they are
    taken as relative to ``origin`` (default :data:`~bslam.gnss.fixes.DEFAULT_ORIGIN`). Latitude /
    longitude columns are converted at ``origin``, else the file's origin line, else
    :data:`~bslam.gnss.fixes.DEFAULT_ORIGIN` (never the first fix: the world's ENU frame would then
    depend on the receiver's first error). ``meta['origin_source']``: ``'given'``, ``'file'`` or ``'default'``.
    Raises :class:`~bslam.errors.FileFormatError` naming the file and line for malformed input.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError("file not found", path)
    file_origin = None
    header = None
    rows: list[tuple[int, list[str]]] = []
    with path.open("r", encoding="utf-8") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line:
                continue
            if line.startswith("#"):
                if line.split()[1:2] == ["origin"]:
                    file_origin = _parse_origin(line, path, lineno)
                continue
            cells = [s.strip() for s in line.split(",")]
            if header is None:
                header = cells
                if "t_s" not in header:
                    raise FileFormatError(f"header must name a 't_s' column, got {header}", path, lineno)
                continue
            if len(cells) != len(header):
                raise FileFormatError(f"expected {len(header)} fields, got {len(cells)}", path, lineno)
            rows.append((lineno, cells))
    if header is None:
        raise FileFormatError("no header row", path)
    col = {name: i for i, name in enumerate(header)}
    has_enu = all(k in col for k in ("e_m", "n_m", "u_m"))
    has_llh = all(k in col for k in ("lat_deg", "lon_deg", "alt_m"))
    if not (has_enu or has_llh):
        raise FileFormatError("need columns e_m,n_m,u_m or lat_deg,lon_deg,alt_m", path, 1)
    m = len(rows)
    data = np.zeros((m, len(header)))
    for r, (lineno, cells) in enumerate(rows):
        for j, s in enumerate(cells):
            try:
                data[r, j] = float(s) if s != "" else np.nan
            except ValueError:
                raise FileFormatError(f"column {header[j]!r}: not a number: {s!r}", path, lineno) from None
        for k in ("t_s", "e_m", "n_m", "u_m", "lat_deg", "lon_deg", "alt_m"):
            if k in col and not np.isfinite(data[r, col[k]]):
                raise FileFormatError(f"column {k!r} is not finite", path, lineno)
    if m > 1:
        bad = np.nonzero(np.diff(data[:, col["t_s"]]) <= 0)[0]
        if len(bad):
            raise FileFormatError("t_s must be strictly increasing", path, rows[bad[0] + 1][0])
    org = origin or file_origin
    origin_source = "given" if origin is not None else ("file" if file_origin is not None else "default")
    if has_enu:
        org = org or DEFAULT_ORIGIN
        enu = data[:, [col["e_m"], col["n_m"], col["u_m"]]]
        if origin is not None and file_origin is not None and origin != file_origin and m:
            # the ENU columns are relative to the file's origin: re-express them at the requested one
            enu = geodetic_to_enu(*enu_to_geodetic(enu, file_origin), origin).reshape(m, 3)
    else:
        llh = data[:, [col["lat_deg"], col["lon_deg"], col["alt_m"]]]
        org = org or DEFAULT_ORIGIN
        enu = geodetic_to_enu(llh[:, 0], llh[:, 1], llh[:, 2], org).reshape(m, 3)
    cov = np.broadcast_to(np.diag([default_sigma_h_m**2, default_sigma_h_m**2, default_sigma_v_m**2]),
                          (m, 3, 3)).copy()
    for name, (a, b) in _COV_IDX.items():
        if name in col:
            cov[:, a, b] = cov[:, b, a] = data[:, col[name]]

    def opt(name, dtype, default=None):
        if name not in col:
            return None
        v = data[:, col[name]]
        if default is not None:
            v = np.where(np.isfinite(v), v, default)  # empty cells get the default
        elif not np.all(np.isfinite(v)):
            return None
        return v.astype(dtype)

    return GnssFixes(t_s=data[:, col["t_s"]], enu=enu, cov=cov, t_valid_s=opt("t_valid_s", float),
                     quality=opt("quality", np.int64, 1), num_sats=opt("num_sats", np.int64, 10), origin=org,
                     meta={"source": str(path), "origin_source": origin_source})


def describe_origin(fixes: GnssFixes) -> str:
    """``'lat ... lon ... alt ... m (where it came from)'``: the ENU origin fixes were read at."""
    o = fixes.origin
    why = {"given": "given", "file": "the file's origin line", "first-fix": "the first fix",
           "default": "bslam's default origin (the one 'bslam gnss' uses); --origin LAT LON ALT to change"}
    src = fixes.meta.get("origin_source")
    return (f"lat {o.lat_deg:.8f} lon {o.lon_deg:.8f} alt {o.alt_m:.3f} m"
            + (f" ({why.get(src, src)})" if src else ""))


# ----------------------------------------------------------------------------- NMEA

def nmea_checksum(body: str) -> str:
    """Checksum of a sentence body (the text between ``$`` and ``*``): XOR of its bytes, 2 hex digits."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def format_nmea(body: str) -> str:
    """``$BODY*CS`` for a sentence body without ``$``."""
    return f"${body}*{nmea_checksum(body)}"


def _deg_to_nmea(value: float, is_lat: bool) -> tuple[str, str]:
    hemi = ("N" if value >= 0 else "S") if is_lat else ("E" if value >= 0 else "W")
    a = abs(value)
    d = int(a)
    minutes = (a - d) * 60.0
    if round(minutes, 7) >= 60.0:
        d, minutes = d + 1, 0.0
    width = 2 if is_lat else 3
    return f"{d:0{width}d}{minutes:010.7f}", hemi


def _nmea_to_deg(field: str, hemi: str, is_lat: bool, path, lineno) -> float:
    width = 2 if is_lat else 3
    try:
        d = int(field[:width])
        minutes = float(field[width:])
    except ValueError:
        raise FileFormatError(f"bad {'latitude' if is_lat else 'longitude'} field {field!r}", path, lineno) from None
    v = d + minutes / 60.0
    ok = ("N", "S") if is_lat else ("E", "W")
    if hemi not in ok:
        raise FileFormatError(f"bad hemisphere {hemi!r}", path, lineno)
    return -v if hemi in ("S", "W") else v


def _utc(epoch: _dt.datetime, t: float) -> _dt.datetime:
    # round to the millisecond the sentences carry
    return epoch + _dt.timedelta(microseconds=round(t * 1e6 / 1000) * 1000)


def _hms(ts: _dt.datetime) -> str:
    return f"{ts.hour:02d}{ts.minute:02d}{ts.second:02d}.{ts.microsecond // 1000:03d}"


def nmea_sentences(fixes: GnssFixes, epoch: _dt.datetime = DEFAULT_EPOCH, talker: str = "GP",
                   with_gst: bool = True, uere_m: float = 1.0) -> list[str]:
    """The sentences (without line ends) of :func:`write_nmea`."""
    if epoch.tzinfo is None:
        raise InputError("write_nmea: epoch must be timezone-aware (UTC)")
    lat, lon, alt = enu_to_geodetic(fixes.enu, fixes.origin)
    sig = fixes.sigma
    out = []
    m = len(fixes)
    vel = np.zeros((m, 3))
    if m > 1:
        vel = np.gradient(fixes.enu, fixes.t_s, axis=0)
    for i in range(m):
        ts = _utc(epoch, float(fixes.t_s[i]))
        hms = _hms(ts)
        la, lh = _deg_to_nmea(float(lat[i]), True)
        lo, oh = _deg_to_nmea(float(lon[i]), False)
        sh = math.hypot(sig[i, 0], sig[i, 1]) / math.sqrt(2.0)
        hdop = max(sh / uere_m, 0.01)
        q = int(fixes.quality[i])
        out.append(format_nmea(
            f"{talker}GGA,{hms},{la},{lh},{lo},{oh},{q},{int(fixes.num_sats[i]):02d},{hdop:.2f},"
            f"{alt[i]:.4f},M,0.000,M,,"
        ))
        if with_gst:
            rms = math.sqrt(float(np.sum(sig[i] ** 2)))
            out.append(format_nmea(
                f"{talker}GST,{hms},{rms:.4f},{max(sig[i, 0], sig[i, 1]):.4f},{min(sig[i, 0], sig[i, 1]):.4f},"
                f"{0.0 if sig[i, 1] >= sig[i, 0] else 90.0:.1f},{sig[i, 1]:.4f},{sig[i, 0]:.4f},{sig[i, 2]:.4f}"
            ))
        speed_kn = math.hypot(vel[i, 0], vel[i, 1]) / _KNOT_MPS
        course = math.degrees(math.atan2(vel[i, 0], vel[i, 1])) % 360.0
        status = "A" if q > 0 else "V"
        out.append(format_nmea(
            f"{talker}RMC,{hms},{status},{la},{lh},{lo},{oh},{speed_kn:.3f},{course:.2f},"
            f"{ts.day:02d}{ts.month:02d}{ts.year % 100:02d},,,{'A' if q > 0 else 'N'}"
        ))
    return out


def write_nmea(path, fixes: GnssFixes, epoch: _dt.datetime = DEFAULT_EPOCH, talker: str = "GP",
               with_gst: bool = True, uere_m: float = 1.0) -> Path:
    """Write fixes as NMEA 0183 (GGA [+ GST] + RMC per fix, CRLF line ends), atomically.

    ``uere_m`` converts the reported horizontal sigma to the HDOP field (``HDOP = σ / uere``).
    """
    return atomic_write_text(path, "\r\n".join(nmea_sentences(fixes, epoch, talker, with_gst, uere_m)) + "\r\n")


def _split_sentence(line: str, path, lineno, check: bool) -> list[str] | None:
    s = line.strip()
    if not s:
        return None
    if not s.startswith("$"):
        raise FileFormatError(f"NMEA sentence must start with '$': {s[:20]!r}", path, lineno)
    body, star, cs = s[1:].partition("*")
    if star:
        if check and cs.strip().upper() != nmea_checksum(body):
            raise FileFormatError(f"checksum mismatch: got {cs!r}, computed {nmea_checksum(body)}", path, lineno)
    elif check:
        raise FileFormatError("missing checksum", path, lineno)
    return body.split(",")


def read_nmea(path, origin: GeodeticOrigin | None = None, epoch: _dt.datetime | None = None,
              check_checksum: bool = True, uere_m: float = 1.0, date: _dt.date | None = None) -> GnssFixes:
    """Read GGA fixes (with GST sigmas and RMC dates where present) from an NMEA 0183 log.

    Parameters
    ----------
    origin : ENU origin; default the first fix
    epoch : UTC time of ``t_s = 0``; default the first fix's time
    check_checksum : reject sentences with a missing or wrong checksum
    uere_m : used when no GST gives the sigmas (see the module doc)
    date : UTC date for logs without RMC; default 2000-01-01 (times of day then still increase
        across midnight, as a day is added whenever the time of day goes back by > 12 h)

    Returns
    -------
    GnssFixes with ``quality`` and ``num_sats`` from GGA; GGA sentences with quality 0 (no fix) are skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError("file not found", path)
    recs = []  # dicts per GGA epoch
    cur_date = None
    gst: dict[str, tuple] = {}
    with path.open("r", encoding="ascii", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            fields = _split_sentence(line, path, lineno, check_checksum)
            if fields is None:
                continue
            kind = fields[0][2:] if len(fields[0]) == 5 else fields[0]
            try:
                if kind == "RMC" and len(fields) > 9 and fields[9]:
                    d = fields[9]
                    yy = int(d[4:6])  # two-digit year: 80..99 -> 19yy, 00..79 -> 20yy
                    cur_date = _dt.date((1900 if yy >= 80 else 2000) + yy, int(d[2:4]), int(d[0:2]))
                    if recs and recs[-1]["hms"] == fields[1]:
                        recs[-1]["date"] = cur_date
                elif kind == "GST" and len(fields) >= 9:
                    gst[fields[1]] = (float(fields[6]), float(fields[7]), float(fields[8]))
                    if recs and recs[-1]["hms"] == fields[1]:
                        recs[-1]["gst"] = gst[fields[1]]
                elif kind == "GGA":
                    if len(fields) < 12:
                        raise FileFormatError(f"GGA needs at least 12 fields, got {len(fields)}", path, lineno)
                    q = int(fields[6]) if fields[6] else 0
                    if q == 0 or not fields[2]:
                        continue
                    lat = _nmea_to_deg(fields[2], fields[3], True, path, lineno)
                    lon = _nmea_to_deg(fields[4], fields[5], False, path, lineno)
                    alt = float(fields[9]) + (float(fields[11]) if fields[11] else 0.0)
                    hms = fields[1]
                    tod = int(hms[0:2]) * 3600 + int(hms[2:4]) * 60 + float(hms[4:])
                    recs.append({"hms": hms, "tod": tod, "lat": lat, "lon": lon, "alt": alt, "q": q,
                                 "ns": int(fields[7]) if fields[7] else 0,
                                 "hdop": float(fields[8]) if fields[8] else float("nan"),
                                 "gst": gst.get(hms), "date": None, "prov": cur_date, "line": lineno})
            except (ValueError, IndexError) as e:
                raise FileFormatError(f"malformed {kind} sentence ({e})", path, lineno) from None
    if not recs:
        raise FileFormatError("no GGA fixes found", path)
    # absolute times
    # date of each fix: its own RMC, else the latest RMC before it, else the first RMC seen, else `date`
    first_date = next((r["date"] or r["prov"] for r in recs if (r["date"] or r["prov"])), None)
    base_date = first_date or date or _dt.date(2000, 1, 1)
    abs_t = []
    day_add = 0.0
    prev = None
    for r in recs:
        d = r["date"] or r["prov"] or base_date
        t = (d - base_date).days * 86400.0 + r["tod"] + day_add
        if prev is not None and t < prev - 43200.0:  # time of day wrapped past midnight without a new date
            day_add += 86400.0
            t += 86400.0
        prev = t
        abs_t.append(t)
    abs_t = np.array(abs_t)
    t_first = _dt.datetime.combine(base_date, _dt.time(0, tzinfo=_dt.UTC))
    if epoch is None:
        t_s = abs_t - abs_t[0]
        epoch_used = t_first + _dt.timedelta(seconds=float(abs_t[0]))
    else:
        t_s = abs_t - (epoch - t_first).total_seconds()
        epoch_used = epoch
    bad = np.nonzero(np.diff(t_s) <= 0)[0]
    if len(bad):
        raise FileFormatError("fix times must be strictly increasing", path, recs[bad[0] + 1]["line"])
    llh = np.array([[r["lat"], r["lon"], r["alt"]] for r in recs])
    org = origin or GeodeticOrigin(*llh[0])
    origin_source = "given" if origin is not None else "first-fix"
    enu = geodetic_to_enu(llh[:, 0], llh[:, 1], llh[:, 2], org).reshape(-1, 3)
    cov = np.zeros((len(recs), 3, 3))
    for i, r in enumerate(recs):
        if r["gst"] is not None:
            slat, slon, salt = r["gst"]
            cov[i] = np.diag([slon**2, slat**2, salt**2])
        else:
            h = r["hdop"] * uere_m if np.isfinite(r["hdop"]) else uere_m
            cov[i] = np.diag([h**2, h**2, (2 * h) ** 2])
    return GnssFixes(t_s=t_s, enu=enu, cov=cov, quality=[r["q"] for r in recs], num_sats=[r["ns"] for r in recs],
                     origin=org, meta={"source": str(path), "epoch_utc": epoch_used.isoformat(),
                                       "origin_source": origin_source})


# ----------------------------------------------------------------------------- GPX

def write_gpx(path, fixes: GnssFixes, epoch: _dt.datetime = DEFAULT_EPOCH, name: str = "bslam gnss",
              uere_m: float = 1.0) -> Path:
    """Write fixes as a GPX 1.1 track (one segment), atomically."""
    if epoch.tzinfo is None:
        raise InputError("write_gpx: epoch must be timezone-aware (UTC)")
    lat, lon, alt = enu_to_geodetic(fixes.enu, fixes.origin)
    sig = fixes.sigma
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<gpx version="1.1" creator="bslam" xmlns="http://www.topografix.com/GPX/1/1">',
        f"  <trk><name>{escape(name)}</name><trkseg>",
    ]
    for i in range(len(fixes)):
        ts = _utc(epoch, float(fixes.t_s[i]))
        hdop = math.hypot(sig[i, 0], sig[i, 1]) / math.sqrt(2.0) / uere_m
        parts.append(
            f'    <trkpt lat="{lat[i]:.9f}" lon="{lon[i]:.9f}"><ele>{alt[i]:.4f}</ele>'
            f"<time>{ts.strftime('%Y-%m-%dT%H:%M:%S')}.{ts.microsecond // 1000:03d}Z</time>"
            f"<sat>{int(fixes.num_sats[i])}</sat><hdop>{hdop:.2f}</hdop></trkpt>"
        )
    parts += ["  </trkseg></trk>", "</gpx>"]
    return atomic_write_text(path, "\n".join(parts) + "\n")
