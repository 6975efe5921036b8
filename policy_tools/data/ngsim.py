"""NGSIM vehicle-trajectory files in the three layouts users meet.

* the raw whitespace-separated ``trajectories-*.txt`` files (18 columns, no header);
* the header-less 18-column CSV (the same columns, comma-separated);
* the official data.transportation.gov export: a header (mixed case, e.g. ``v_length``), 25 columns,
  UTF-8 BOM, CRLF, quoted thousands (``"1,156"``), unsorted and duplicated rows, and vehicle IDs
  reused across periods.

Vehicles are keyed on (Location, Vehicle_ID, Total_Frames), so a reused ID is a different vehicle.  Time
comes from Global_Time (milliseconds), never from Frame_ID (renumbered in resampled files).  Lengths are
converted from feet to metres.  The road frame: x = Local_Y (along the road), y = -Local_X (Local_X grows
to the right, lane 1 is the leftmost), so y points left as in ROS REP-103.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .tracks import DataError, NumberedLanes, ReadReport, VehicleTrack, split_at_gaps

FT = 0.3048

RAW_COLUMNS = ("vehicle_id", "frame_id", "total_frames", "global_time", "local_x", "local_y", "global_x",
               "global_y", "v_length", "v_width", "v_class", "v_vel", "v_acc", "lane_id", "preceding",
               "following", "space_headway", "time_headway")
NEEDED = ("vehicle_id", "total_frames", "global_time", "local_x", "local_y", "v_length", "v_width", "lane_id")


@dataclass
class NgsimScene(NumberedLanes):
    source: str
    dt: float
    tracks: dict[str, VehicleTrack]
    layout: str
    t0_ms: float = 0.0  # Global_Time of t = 0



def _number(text: str) -> float:
    return float(text.replace(",", "").strip())


def _open_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: no such NGSIM file") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None


def read_ngsim(path: str | Path, location: str | None = None) -> tuple[NgsimScene, ReadReport]:
    """Read an NGSIM trajectory file of any of the three layouts."""
    path = Path(path)
    text = _open_text(path)
    lines = text.splitlines()
    if not lines:
        raise DataError(f"{path}: empty file")
    first = lines[0]
    report = ReadReport(str(path))
    if "vehicle_id" in first.lower():
        layout = "export"
        reader = csv.reader(io.StringIO(text))
        header = [h.strip().lower() for h in next(reader)]
        missing = [c for c in NEEDED if c not in header]
        if missing:
            raise DataError(f"{path}: header lacks column(s) {missing} (has {header})")
        col = {name: header.index(name) for name in NEEDED}
        loc_col = header.index("location") if "location" in header else None
        rows = ((n + 2, r) for n, r in enumerate(reader))
        width = len(header)
    else:
        layout = "csv18" if "," in first else "txt"
        col = {name: RAW_COLUMNS.index(name) for name in NEEDED}
        loc_col = None
        width = len(RAW_COLUMNS)
        if layout == "csv18":
            rows = ((n + 1, r) for n, r in enumerate(csv.reader(io.StringIO(text))))
        else:
            rows = ((n + 1, ln.split()) for n, ln in enumerate(lines))
        ncol = len(next(csv.reader([first])) if layout == "csv18" else first.split())
        if ncol != width:
            raise DataError(f"{path}: line 1 has {ncol} columns; an NGSIM file without a header has {width}")
    loc_default = location or path.stem
    records: dict[tuple[str, int, int], list[tuple[float, ...]]] = {}
    for lineno, r in rows:
        if not r or all(not f.strip() for f in r):
            continue
        report.rows += 1
        if len(r) != width:
            report.skip("rows with a wrong number of columns", f"line {lineno}: {len(r)} columns, expected {width}")
            continue
        try:
            vals = {}
            for name, c in col.items():
                try:
                    vals[name] = _number(r[c])
                except ValueError:
                    raise DataError(f"field '{name}' value {r[c]!r}") from None
        except DataError as exc:
            report.skip("rows with a non-numeric field", f"line {lineno}: {exc}")
            continue
        if not all(np.isfinite(v) for v in vals.values()):
            report.skip("rows with a non-finite field", f"line {lineno}")
            continue
        loc = r[loc_col].strip() if loc_col is not None else loc_default
        key = (loc, int(vals["vehicle_id"]), int(vals["total_frames"]))
        records.setdefault(key, []).append(
            (vals["global_time"], vals["local_y"] * FT, -vals["local_x"] * FT, vals["lane_id"],
             vals["v_length"] * FT, vals["v_width"] * FT))
    if report.rows == 0:
        raise DataError(f"{path}: no data rows")
    if sum(report.skipped.values()) > 0.5 * report.rows:
        report.log()
        raise DataError(f"{path}: {sum(report.skipped.values())} of {report.rows} rows unusable; "
                        f"not an NGSIM trajectory file? ({'; '.join(report.examples[:2])})")
    # times in s from the file's first Global_Time (ms; exact in float64), keeping sub-ms precision
    t0_ms = min(r[0] for recs in records.values() for r in recs) if records else 0.0
    tracks: dict[str, VehicleTrack] = {}
    steps = []
    for (loc, vid, total), recs in records.items():
        a = np.array(recs)
        a[:, 0] = (a[:, 0] - t0_ms) / 1000.0
        a = a[np.argsort(a[:, 0], kind="stable")]
        dup = np.diff(a[:, 0]) == 0
        if dup.any():
            same = np.all(a[1:][dup] == a[:-1][dup], axis=1)
            for _ in range(int(same.sum())):
                report.skip("duplicate rows", f"vehicle {vid} ({loc}, Total_Frames {total})")
            for _ in range(int((~same).sum())):
                report.skip("conflicting duplicate rows (first kept)", f"vehicle {vid} ({loc}, Total_Frames {total})")
            a = a[np.concatenate([[True], ~dup])]
        if len(a) > 1:
            steps.append(np.median(np.diff(a[:, 0])))
        tracks[f"{loc}/{vid}/{total}"] = a  # type: ignore[assignment]
    dt = float(np.median(steps)) if steps else 0.1
    out: dict[str, VehicleTrack] = {}
    for name, a in tracks.items():
        a = np.asarray(a)
        for n, sl in enumerate(split_at_gaps(a[:, 0], dt)):
            seg = a[sl]
            vid = name if n == 0 else f"{name}#{n}"
            out[vid] = VehicleTrack(vid, seg[:, 0], seg[:, 1], seg[:, 2], seg[:, 3].astype(int),
                                    float(np.median(seg[:, 4])), float(np.median(seg[:, 5])))
            report.used += len(seg)
    report.log()
    return NgsimScene(str(path), dt, out, layout, t0_ms), report
