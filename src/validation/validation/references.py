"""Readers of reference joint angles (optical motion capture, other IMU systems, truth).

Every reader returns an :class:`AngleSeries`: timestamps in seconds on the
reference's own clock and contract joint angles (``marcha_common.contract.JOINT_NAMES``)
in **radians** with the project's clinical signs (flexion, adduction, internal
rotation, dorsiflexion positive). NaN marks a missing sample. No rclpy here.

Supported formats (``fmt``):

``vicon``  Vicon Nexus CSV export, section ``Model Outputs``: a line with the
    section name, a line with the rate (Hz), a ``Subject:Variable`` row (name on the
    X column of each triplet), an axis row (``Frame,Sub Frame,X,Y,Z,...``), a units
    row (``,,deg,deg,deg``), then ``frame, sub frame, values``; a blank line ends
    the section. Empty cells are gaps. ``t = (Frame − 1)/rate``.
``c3d``    C3D file (read with the ``c3d`` package): model outputs stored as POINT
    data labelled like ``RKneeAngles``; unit from ``POINT:ANGLE_UNITS``; invalid
    samples (residual −1) are gaps. ``t = (frame − 1)/POINT:RATE``.
``techmcs`` A *guess* at a Tech MCS (Technaid) angle export. No Tech MCS Studio export
    format could be confirmed (no public specification or example file was found; the
    only public code for the system, MOCAP4ROS2's Technaid driver, reads the hub's live
    IMU stream, not an exported file), so this reader accepts a generic layout and says
    so in a warning on every read: optional metadata lines, a header row with a time
    column (``Time``, ``Time (s)``, ``Time (ms)``, ``t``) and angle columns named side +
    joint (``RKnee``, ``R Knee``, ``RIGHT_HIP``, ``LAnkle``...) with an optional unit
    suffix ``(deg)``/``[rad]`` (degrees when none), delimiter ``,`` ``;`` or tab,
    decimal comma allowed with ``;``, each column taken as the sagittal angle (hip/knee
    flexion, ankle dorsiflexion positive). The documented way in for a real Tech MCS
    file is ``csv`` with an explicit mapping (``docs/techmcs_map_example.yaml``), after
    checking its columns, units and signs.
``truth``  The simulator's ground-truth / ``reprocess --csv`` angle CSV: ``stamp``
    (s) + one column per contract joint name, radians.
``csv``    Any CSV with one header row and a column mapping (``--map`` / YAML).
``mvnx``   Xsens MVN MVNX export (XML): the ``jointAngle`` of every ``normal`` frame,
    ``t = time/1000``; columns ``<joint label>:<x|y|z>`` in degrees, mapped to the
    contract by :data:`validation.mvnx.MVN_JOINT_MAP` (names and signs documented in
    :mod:`validation.mvnx`).

Plug-in Gait (Vicon, C3D) to the project's signs — PiG's ``<S>HipAngles`` X =
flexion +, Y = adduction +, Z = internal rotation + (both sides, PiG already
mirrors the left), ``<S>KneeAngles`` X = flexion +, ``<S>AnkleAngles`` X =
dorsiflexion +: every default mapping has sign +1, unit deg.

Column mapping spec: ``joint=column[:unit[:sign]]`` (``knee_flexion_r=RKneeFlex:deg:-1``),
unit ``deg`` or ``rad``; without a unit the column header's own unit
(``RKneeFlex (deg)``, a Nexus units row) is used, and a column with no unit anywhere
is refused rather than guessed. A YAML mapping file holds
``{time: {column: Time, unit: s}, joints: {knee_flexion_r: "RKneeFlex:deg:-1", ...}}``
(a joint may also be ``{column: ..., unit: ..., sign: ...}``).
"""
from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from marcha_common.contract import JOINT_NAMES
from validation.angle_series import (_ANGLE_UNITS, _TIME_UNITS, AngleSeries, ColumnMap, ReferenceFormatError,
                                     load_map_file, parse_map_spec, plug_in_gait_map)

FORMATS = ("vicon", "c3d", "techmcs", "truth", "csv", "mvnx")
_NEXUS_SECTIONS = ("Model Outputs", "Trajectories", "Devices", "Joints", "Segments")
_ROWS_PER_BLOCK = 20_000
_MAX_LINE_CHARS = csv.field_size_limit()    # 131072: some thousand columns of numbers

__all__ = ["AngleSeries", "ReferenceFormatError", "ColumnMap", "FORMATS", "parse_map_spec", "load_map_file",
           "read_reference", "read_angle_csv", "detect_format", "nan_spans", "sanity_warnings",
           "plug_in_gait_map", "write_angle_csv", "require_increasing"]


# --- a parsed table of numbers ----------------------------------------------------------

@dataclass
class _Table:
    t: np.ndarray                 # (N,) s
    columns: dict                 # name -> (N,) float, NaN = empty cell
    units: dict                   # name -> 'deg' | 'rad' | other str | None


def _float_cell(text: str, decimal_comma: bool, where: str) -> float:
    text = text.strip()
    if text == "" or text.lower() in ("nan", "na", "null"):
        return math.nan
    if decimal_comma:
        text = text.replace(",", ".")
    try:
        return float(text)
    except ValueError:
        raise ReferenceFormatError(f"{where}: {text!r} is not a number") from None


def require_increasing(t: np.ndarray, error) -> None:
    """Raise ``error(i)`` at the first sample ``i`` whose successor's time does not increase.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, any unit.
    error : callable
        ``error(i)`` returns the exception to raise for samples ``i`` and ``i + 1``, in the
        caller's terms (row or frame numbers, unit).
    """
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise error(int(bad[0]))


def _check_time(t: np.ndarray, path, what: str = "time") -> None:
    if t.size < 2:
        raise ReferenceFormatError(f"{path}: fewer than two samples")
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise ReferenceFormatError(f"{path}: {what} missing in data row {i + 1}")
    require_increasing(t, lambda i: ReferenceFormatError(
        f"{path}: {what} does not increase at data row {i + 2} ({t[i]:.6g} then {t[i + 1]:.6g})"))


def _apply_maps(table: _Table, maps, path, fmt: str, *, required=()) -> AngleSeries:
    """Convert mapped columns to radians with their sign.

    ``required``: joints whose column must exist (the user's own mapping); a
    default mapping's column that is absent is simply not read.
    """
    angles, columns, warnings = {}, {}, []
    required = set(required)
    for m in maps:
        if m.column not in table.columns:
            if m.joint in required:
                close = [c for c in table.columns if c.lower().replace(" ", "") == m.column.lower().replace(" ", "")]
                hint = (f" (did you mean {close[0]!r}?)" if close
                        else f"; columns: {', '.join(list(table.columns)[:12])}")
                raise ReferenceFormatError(f"{path}: no column {m.column!r} for {m.joint}{hint}")
            continue
        unit = m.unit
        col_unit = table.units.get(m.column)
        if unit is None:
            if col_unit is None:
                raise ReferenceFormatError(f"{path}: column {m.column!r} has no unit; give it in the mapping "
                                           f"({m.joint}={m.column}:deg or :rad)")
            if col_unit not in ("deg", "rad"):
                raise ReferenceFormatError(f"{path}: column {m.column!r} is in {col_unit!r}, not an angle unit")
            unit = col_unit
        elif col_unit in ("deg", "rad") and col_unit != unit:
            warnings.append(f"{path}: column {m.column!r} says {col_unit} but the mapping says {unit}; "
                            f"using the mapping")
        x = table.columns[m.column] * m.sign
        angles[m.joint] = np.radians(x) if unit == "deg" else x.copy()
        columns[m.joint] = ColumnMap(m.joint, m.column, unit, m.sign).describe()
    if not angles:
        raise ReferenceFormatError(f"{path}: no column maps to a contract joint "
                                   f"(columns: {', '.join(list(table.columns)[:12])}); use --map")
    series = AngleSeries(t=table.t, angles=angles, source=str(path), fmt=fmt, columns=columns, warnings=warnings)
    series.warnings += sanity_warnings(series)
    return series


# --- readers ----------------------------------------------------------------------------

def _read_lines(path) -> list:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ReferenceFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    if "\x00" in text:
        raise ReferenceFormatError(f"{path}: binary content, not a CSV text file")
    lines = text.splitlines()
    for i, ln in enumerate(lines):
        if len(ln) > _MAX_LINE_CHARS:  # also keeps every field within the csv module's limit
            raise ReferenceFormatError(f"{path}: line {i + 1} is {len(ln)} characters long (at most "
                                       f"{_MAX_LINE_CHARS}); not a table of numbers")
    return lines


def _read_nexus(path) -> _Table:
    lines = _read_lines(path)
    rows = list(csv.reader(lines))
    start = next((i for i, r in enumerate(rows) if r and r[0].strip() == "Model Outputs"), None)
    if start is None:
        raise ReferenceFormatError(f"{path}: no 'Model Outputs' section (a Nexus CSV export of model outputs "
                                   f"is expected)")
    i = start + 1
    try:
        rate = float(rows[i][0])
    except (IndexError, ValueError):
        raise ReferenceFormatError(f"{path}: line {i + 1}: expected the 'Model Outputs' rate (Hz)") from None
    if not rate > 0:
        raise ReferenceFormatError(f"{path}: line {i + 1}: rate {rate:g} Hz is not positive")
    if len(rows) < i + 4:
        raise ReferenceFormatError(f"{path}: 'Model Outputs' section ends before its header rows")
    names_row, axis_row, units_row = rows[i + 1], rows[i + 2], rows[i + 3]
    if len(axis_row) < 2 or axis_row[0].strip() != "Frame":
        raise ReferenceFormatError(f"{path}: line {i + 3}: expected 'Frame,Sub Frame,X,Y,Z,...'")
    col_names, subjects, current = {}, set(), None
    for c in range(2, len(axis_row)):
        cell = names_row[c].strip() if c < len(names_row) else ""
        if cell:
            subject, _, var = cell.rpartition(":")
            subjects.add(subject)
            current = var
        axis = axis_row[c].strip()
        if current is None or not axis:
            continue
        name = f"{current}:{axis}"
        if name in col_names.values():
            raise ReferenceFormatError(f"{path}: {name} appears twice (subjects: {', '.join(sorted(subjects))}); "
                                       f"export one subject per file")
        col_names[c] = name
    units = {}
    for c, name in col_names.items():
        u = units_row[c].strip().lower() if c < len(units_row) else ""
        units[name] = _ANGLE_UNITS.get(u, u or None)
    data = []
    for j in range(i + 4, len(rows)):
        r = rows[j]
        if not r or all(not x.strip() for x in r):
            break
        if r[0].strip() in _NEXUS_SECTIONS:
            break
        data.append((j + 1, r))
    if len(data) < 2:
        raise ReferenceFormatError(f"{path}: 'Model Outputs' section has fewer than two data rows")
    frames = np.empty(len(data))
    values = {name: np.full(len(data), math.nan) for name in col_names.values()}
    for k, (lineno, r) in enumerate(data):
        frames[k] = _float_cell(r[0], False, f"{path}: line {lineno}, column Frame")
        for c, name in col_names.items():
            if c < len(r):
                values[name][k] = _float_cell(r[c], False, f"{path}: line {lineno}, column {name}")
    t = (frames - 1.0) / rate
    _check_time(t, path, "Frame")
    return _Table(t=t, columns=values, units=units)


def _read_c3d(path) -> _Table:
    try:
        import c3d
    except ImportError:
        raise ReferenceFormatError(f"{path}: reading C3D needs the 'c3d' package (pip install c3d==0.6.0)") from None
    import warnings as _warnings
    path = Path(path)
    try:
        with open(path, "rb") as handle, _warnings.catch_warnings():
            _warnings.simplefilter("ignore")  # the c3d package warns about optional parameters
            reader = c3d.Reader(handle)
            labels = [s.strip() for s in reader.point_labels]
            rate = float(reader.point_rate)
            first = int(reader.first_frame)
            declared = int(reader.frame_count)
            frames = [p[:, :4].copy() for _, p, _ in reader.read_frames(copy=True)]
            units_param = reader.get("POINT:ANGLE_UNITS")
            angle_units = units_param.string_value.strip().lower() if units_param is not None else None
            angles_param = reader.get("POINT:ANGLES")
            angle_labels = ({s.strip().rpartition(":")[2] for s in angles_param.string_array}
                            if angles_param is not None else None)
    except ReferenceFormatError:
        raise
    except OSError as exc:
        raise ReferenceFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except Exception as exc:  # the c3d package raises many types on a corrupt file
        raise ReferenceFormatError(f"{path}: not a readable C3D file ({exc.__class__.__name__}: {exc})") from None
    if not rate > 0:
        raise ReferenceFormatError(f"{path}: POINT:RATE {rate:g} is not positive")
    if len(frames) < 2:
        raise ReferenceFormatError(f"{path}: fewer than two frames")
    if len(frames) != declared:  # a truncated file ends the frame iterator early, without an error
        raise ReferenceFormatError(f"{path}: holds {len(frames)} of the {declared} frames its header declares "
                                   f"(truncated or damaged)")
    pts = np.stack(frames)                                  # (N, P, 4): x y z residual
    xyz = pts[:, :, :3].astype(float)
    xyz[pts[:, :, 3] < 0] = np.nan                          # residual −1 marks an invalid sample
    t = (first - 1 + np.arange(len(frames))) / rate
    columns, units = {}, {}
    for p, label in enumerate(labels):
        var = label.rpartition(":")[2]                      # drop a 'Subject:' prefix
        if var in [c.rpartition(":")[0] for c in columns]:
            raise ReferenceFormatError(f"{path}: point label {var} appears twice; one subject per file")
        is_angle = angle_labels is None or var in angle_labels or var.endswith("Angles")
        for a, axis in enumerate("XYZ"):
            columns[f"{var}:{axis}"] = xyz[:, p, a]
            units[f"{var}:{axis}"] = (_ANGLE_UNITS.get(angle_units, angle_units) if angle_units else None) \
                if is_angle else "mm"
    return _Table(t=t, columns=columns, units=units)


def _sniff_delimiter(header: str) -> str:
    counts = {d: header.count(d) for d in (",", ";", "\t")}
    return max(counts, key=counts.get)


_UNIT_SUFFIX = re.compile(r"^(.*?)\s*[\(\[]\s*([^\)\]]+)\s*[\)\]]\s*$")


def _split_unit(name: str):
    m = _UNIT_SUFFIX.match(name)
    if m:
        return m.group(1).strip(), m.group(2).strip().lower()
    return name.strip(), None


def _read_header_csv(path, *, header_pred=None) -> tuple:
    """A CSV with one header row (the first row satisfying ``header_pred``, else the first row).

    Returns ``(header names (unit suffix stripped), units, data rows (lineno, cells), decimal_comma)``.
    """
    lines = _read_lines(path)
    nonblank = [(i, ln) for i, ln in enumerate(lines) if ln.strip()]
    if not nonblank:
        raise ReferenceFormatError(f"{path}: empty file")
    h = 0
    if header_pred is not None:
        h = next((k for k, (_, ln) in enumerate(nonblank) if header_pred(ln)), None)
        if h is None:
            raise ReferenceFormatError(f"{path}: no header row with a time column")
    hline_no, hline = nonblank[h]
    delim = _sniff_delimiter(hline)
    header = next(csv.reader([hline], delimiter=delim))
    names, units = [], {}
    for cell in header:
        name, unit = _split_unit(cell)
        names.append(name)
        units[name] = _ANGLE_UNITS.get(unit, unit) if unit else None
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ReferenceFormatError(f"{path}: column {dup!r} appears twice in the header (line {hline_no + 1})")
    rows = [(i + 1, next(csv.reader([ln], delimiter=delim))) for i, ln in nonblank[h + 1:]]
    return names, units, rows, delim == ";"


def _columns_from_rows(path, names, rows, decimal_comma) -> dict:
    if not decimal_comma and rows:
        # Fast path: a complete numeric table converts in one numpy call; anything else
        # (an empty cell, a ragged row, a bad cell) takes the slow path, which names it.
        try:
            # In blocks: one numpy call holds the GIL, and a Ctrl-C waits for it to return.
            arr = np.concatenate([np.array([r for _, r in rows[k:k + _ROWS_PER_BLOCK]], dtype=float)
                                  .reshape(-1, len(names)) for k in range(0, len(rows), _ROWS_PER_BLOCK)])
            if all(len(r) == len(names) for _, r in rows):
                return {n: arr[:, c].copy() for c, n in enumerate(names)}
        except ValueError:
            pass
    cols = {n: np.full(len(rows), math.nan) for n in names}
    for k, (lineno, r) in enumerate(rows):
        # A short row is a cut or a shifted line, not empty cells (those keep their delimiters).
        if len(r) < len(names) or len(r) > len(names) and any(x.strip() for x in r[len(names):]):
            raise ReferenceFormatError(f"{path}: line {lineno} has {len(r)} fields, the header {len(names)}")
        for c, n in enumerate(names):
            cols[n][k] = _float_cell(r[c], decimal_comma, f"{path}: line {lineno}, column {n!r}")
    return cols


def read_angle_csv(path, fmt: str = "truth", maps=None) -> AngleSeries:
    """The project's angle CSV (``stamp`` s + contract joint columns, rad).

    A unit in a header (``stamp (ms)``, ``knee_flexion_r (deg)``) is honoured; ``maps``
    (ColumnMaps) take joints from other columns or override a joint's column.
    """
    names, units, rows, dec = _read_header_csv(path)
    if not names or names[0] != "stamp":
        raise ReferenceFormatError(f"{path}: first column must be 'stamp' (s), found {names[0]!r}")
    time_unit = (units.get("stamp") or "s").lower()
    if time_unit not in _TIME_UNITS:
        raise ReferenceFormatError(f"{path}: stamp unit {time_unit!r} not one of {', '.join(_TIME_UNITS)}")
    joints = [n for n in names[1:] if n in JOINT_NAMES]
    mapped = {m.column for m in maps or ()}
    unknown = [n for n in names[1:] if n not in JOINT_NAMES and n not in mapped]
    if not joints and not maps:
        raise ReferenceFormatError(f"{path}: no contract joint column ({', '.join(JOINT_NAMES[:5])}, ...)")
    cols = _columns_from_rows(path, names, rows, dec)
    t = cols.pop("stamp") * _TIME_UNITS[time_unit]
    _check_time(t, path, "stamp")
    col_units = {n: units.get(n) or ("rad" if n in joints else None) for n in cols}  # the format's unit: rad
    default = [ColumnMap(j, j, None, 1.0) for j in joints]
    series = _apply_maps(_Table(t, cols, col_units), _merge_maps(default, maps), path, fmt,
                         required=_joints_of(maps))
    for j in set(series.angles) - _joints_of(maps):
        series.columns[j] = f"{j} [{col_units[j]}]"
    if unknown:
        series.warnings.append(f"{path}: ignored columns that are not contract joints: {', '.join(unknown)}")
    return series


_TECHMCS_TIME = {"time": 1.0, "t": 1.0, "tiempo": 1.0}
_SIDE_WORDS = {"r": "r", "right": "r", "l": "l", "left": "l"}
_JOINT_WORDS = {"hip": "hip_flexion", "knee": "knee_flexion", "ankle": "ankle_dorsiflexion"}


def _techmcs_joint(name: str):
    key = re.sub(r"[\s_\-]+", "", name.lower())
    for side_word, side in sorted(_SIDE_WORDS.items(), key=lambda kv: -len(kv[0])):
        if key.startswith(side_word) and key[len(side_word):] in _JOINT_WORDS:
            return f"{_JOINT_WORDS[key[len(side_word):]]}_{side}"
    return None


def _is_techmcs_header(line: str) -> bool:
    cells = next(csv.reader([line], delimiter=_sniff_delimiter(line)))
    if not cells:
        return False
    name, _ = _split_unit(cells[0])
    return name.lower() in _TECHMCS_TIME and any(_techmcs_joint(_split_unit(c)[0]) for c in cells[1:])


def _read_techmcs(path, maps=None) -> AngleSeries:
    names, units, rows, dec = _read_header_csv(path, header_pred=_is_techmcs_header)
    time_unit = (units.get(names[0]) or "s").lower()
    if time_unit not in _TIME_UNITS:
        raise ReferenceFormatError(f"{path}: time column unit {time_unit!r} not one of {', '.join(_TIME_UNITS)}")
    cols = _columns_from_rows(path, names, rows, dec)
    t = cols.pop(names[0]) * _TIME_UNITS[time_unit]
    _check_time(t, path, names[0])
    tunits = {n: (units.get(n) or "deg") for n in cols}  # Tech MCS exports degrees unless the header says otherwise
    default = [ColumnMap(j, n, None, 1.0) for n in cols if (j := _techmcs_joint(n))]
    series = _apply_maps(_Table(t, cols, tunits), _merge_maps(default, maps), path, "techmcs",
                         required=_joints_of(maps))
    guessed = sorted(set(series.angles) - _joints_of(maps))
    if guessed:
        series.warnings.insert(0, f"{path}: read as a Tech MCS export by column names only (no Tech MCS file "
                                  f"specification could be confirmed): {', '.join(series.columns[j] for j in guessed)}"
                                  f" taken as {', '.join(guessed)}; check units and signs, or read it with "
                                  f"--format csv and an explicit --map/--map-file")
    return series


def _read_generic(path, maps, time_col=None, time_scale=1.0) -> AngleSeries:
    if not maps:
        raise ReferenceFormatError(f"{path}: a generic CSV needs a column mapping (--map joint=column:unit:sign)")
    names, units, rows, dec = _read_header_csv(path)
    if time_col is None:
        time_col = next((n for n in names if n.lower() in ("stamp", "time", "t", "timestamp")), None)
        if time_col is None:
            raise ReferenceFormatError(f"{path}: no time column (stamp, time, t); name it in a mapping file")
        tu = (units.get(time_col) or "s").lower()
        if tu not in _TIME_UNITS:
            raise ReferenceFormatError(f"{path}: time column {time_col!r} in {tu!r}, not s or ms")
        time_scale = _TIME_UNITS[tu]
    elif time_col not in names:
        raise ReferenceFormatError(f"{path}: no time column {time_col!r}; columns: {', '.join(names[:12])}")
    cols = _columns_from_rows(path, names, rows, dec)
    t = cols.pop(time_col) * time_scale
    _check_time(t, path, time_col)
    return _apply_maps(_Table(t, cols, {n: units.get(n) for n in cols}), maps, path, "csv", required=_joints_of(maps))


def _joints_of(maps):
    return {m.joint for m in maps or ()}


def _merge_maps(default, override):
    if not override:
        return list(default)
    named = {m.joint for m in override}
    return [m for m in default if m.joint not in named] + list(override)


def detect_format(path) -> str:
    """Guess the format from the suffix and the first lines; raise when it cannot tell."""
    path = Path(path)
    if path.suffix.lower() == ".c3d":
        return "c3d"
    from validation.mvnx import looks_like_mvnx
    if path.suffix.lower() == ".mvnx" or looks_like_mvnx(path):
        return "mvnx"
    lines = _read_lines(path)[:40]
    for ln in lines:
        first = ln.split(",")[0].strip()
        if first in _NEXUS_SECTIONS:
            return "vicon"
    nonblank = [ln for ln in lines if ln.strip()]
    if nonblank:
        head = [_split_unit(c)[0] for c in next(csv.reader([nonblank[0]], delimiter=_sniff_delimiter(nonblank[0])))]
        if head and head[0] == "stamp" and any(h in JOINT_NAMES for h in head):
            return "truth"
    if any(_is_techmcs_header(ln) for ln in nonblank):
        return "techmcs"
    return "csv"


def read_reference(path, fmt: str = "auto", maps=None, *, time_col=None, time_scale=1.0) -> AngleSeries:
    """Read a reference file into an :class:`AngleSeries` (rad, project signs).

    ``fmt``: one of :data:`FORMATS` or ``'auto'``; ``maps``: ColumnMaps (or
    ``joint=column[:unit[:sign]]`` strings) that override (vicon, c3d, techmcs) or
    define (csv) where each joint comes from.
    """
    path = Path(path)
    maps = [parse_map_spec(m) if isinstance(m, str) else m for m in (maps or [])] or None
    if not path.is_file():
        raise ReferenceFormatError(f"{path}: no such file")
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt not in FORMATS:
        raise ReferenceFormatError(f"{path}: unknown format {fmt!r}; one of {', '.join(FORMATS)}")
    if fmt == "vicon":
        return _apply_maps(_read_nexus(path), _merge_maps(plug_in_gait_map(), maps), path, fmt,
                           required=_joints_of(maps))
    if fmt == "c3d":
        return _apply_maps(_read_c3d(path), _merge_maps(plug_in_gait_map(), maps), path, fmt, required=_joints_of(maps))
    if fmt == "techmcs":
        return _read_techmcs(path, maps)
    if fmt == "truth":
        return read_angle_csv(path, "truth", maps)
    if fmt == "mvnx":
        from validation.mvnx import mvn_map, read_mvnx_joint_angles
        t, columns, _, _ = read_mvnx_joint_angles(path)
        table = _Table(t=t, columns=columns, units={c: "deg" for c in columns})
        return _apply_maps(table, _merge_maps(mvn_map(), maps), path, fmt, required=_joints_of(maps))
    return _read_generic(path, maps, time_col, time_scale)


def write_angle_csv(path, t, angles: dict) -> None:
    """Write the project's angle CSV (``stamp`` + joint columns in contract order, rad)."""
    names = [n for n in JOINT_NAMES if n in angles]
    data = np.column_stack([np.asarray(t, float)] + [np.asarray(angles[n], float) for n in names])
    buf = io.StringIO()
    np.savetxt(buf, data, fmt="%.9f", delimiter=",", header=",".join(["stamp"] + names), comments="")
    Path(path).write_text(buf.getvalue())


# --- checks ------------------------------------------------------------------------------

def nan_spans(t, x, min_samples: int = 1) -> list:
    """Runs of NaN in ``x``: list of ``(t_first, t_last, n_samples)`` on ``t``'s clock."""
    bad = ~np.isfinite(np.asarray(x, dtype=float))
    if not bad.any():
        return []
    edges = np.diff(np.concatenate([[0], bad.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(float(t[s]), float(t[e - 1]), int(e - s)) for s, e in zip(starts, ends) if e - s >= min_samples]


def sanity_warnings(series: AngleSeries) -> list:
    """Sign and unit findings that suggest a mapping mistake (reported, never corrected).

    Over a walk the knee is flexed on average (≈ 20°) and never far extended, and
    the hip's mean flexion is positive (≈ 10°); a negative knee mean or a
    clearly negative hip mean suggests an inverted sign. A declared-degree signal
    whose whole range is below 3 looks like radians, a declared-radian one above
    7 (400°) looks like degrees.
    """
    out = []
    for joint, x in series.angles.items():
        fin = x[np.isfinite(x)]
        if fin.size < 10:
            continue
        where = f"{series.source}: {joint} ({series.columns.get(joint, joint)})"
        mean_deg = math.degrees(float(fin.mean()))
        rng_deg = math.degrees(float(fin.max() - fin.min()))
        if joint.startswith("knee_flexion") and mean_deg < 0:
            out.append(f"{where}: mean {mean_deg:.1f}° — knee flexion is positive in this project, so the sign "
                       f"is probably inverted (map it with sign -1 if so; not flipped)")
        if joint.startswith("hip_flexion") and mean_deg < -5:
            out.append(f"{where}: mean {mean_deg:.1f}° — hip flexion is positive in this project, so the sign "
                       f"may be inverted (not flipped)")
        col = series.columns.get(joint, "")
        if "flexion" in joint and "[deg]" in col and 0.3 < rng_deg < 3:
            out.append(f"{where}: range {rng_deg:.2f}° read as degrees, far below a walk's — the column "
                       f"may be in radians")
        if "[rad]" in col and rng_deg > 400:
            out.append(f"{where}: range {rng_deg:.0f}° after reading as radians — looks like degrees")
    return out
