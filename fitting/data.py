"""Creep curves on disk: a small CSV format, its loader (with clear errors) and writer.

Format (UTF-8 text, one header line, comma-separated numbers; a leading byte-order mark, as a
spreadsheet's "CSV UTF-8" export writes, and CRLF line ends are accepted)::

    # Free text comments are allowed anywhere before the header (e.g. a citation).
    # kind: compression          <- "shear" (J(t)) or "compression" (D(t)); required here or
    # material: PEG 1500            as the ``kind=`` argument of :func:`load_curve`
    # temperature: 25 C
    # stress_Pa: 100             <- applied stress, needed for the strain form
    # source: Author (year), journal, table
    time_s,compliance_per_Pa
    0,1.82e-05
    0.5,1.837e-05
    ...

``# key: value`` lines (key: letters, digits, underscore) are metadata; any other ``#`` line is a
free text note. Two data forms are accepted:

* ``time_s,compliance_per_Pa``: the creep compliance J(t) or D(t) in 1/Pa;
* ``time_s,strain`` with the applied stress, either a ``stress_Pa`` column (one value per row)
  or a ``# stress_Pa:`` metadata line; the compliance is strain / stress.
* ``time_s,strain,stress_Pa`` with a stress that changes in time (creep then recovery, stepped
  loads): a :class:`HistoryCurve` (strain, stress; the stress piecewise linear between the
  rows, zero and either sign allowed, not all zero; the strain may fall). The fits superpose
  the law over that history (:func:`fitting.bulk.fit_bulk`, :mod:`fitting.dem`).

Rules, each with an error (:class:`CurveError`, a ``ValueError``) that names the line and column:
time finite, >= 0 and strictly increasing; compliance (or strain) finite and > 0; stress finite
and > 0; the compliance may wiggle (noise) but must not decrease overall -- a curve that falls
is a relaxation modulus or a unit mix-up, not a creep compliance.

:func:`save_curve` writes a :class:`CreepCurve` back in the compliance form, so that
``load_curve(save_curve(c, p))`` returns the same numbers, metadata and notes.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import re
from pathlib import Path

import numpy as np

KINDS = ("shear", "compression")
#: Shipped curves, ``builtin:NAME`` in a fit config. Each CSV carries its citation.
BUILTIN = {"peg1500": "peg1500_purwar1984.csv"}

_META = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*?)\s*$")
_TIME, _COMPLIANCE, _STRAIN, _STRESS = "time_s", "compliance_per_Pa", "strain", "stress_Pa"
_META_ORDER = ("kind", "material", "temperature", "stress_Pa", "source")


class CurveError(ValueError):
    """A creep-curve file is malformed or non-physical; the message names the line/column."""


@dataclasses.dataclass(frozen=True, eq=False)
class CreepCurve:
    """One measured (or model) creep curve under a held stress.

    Attributes:
      time: s, shape ``(n,)``, strictly increasing, >= 0 (read-only array).
      compliance: 1/Pa, shape ``(n,)``, > 0: J(t) in shear, D(t) in compression (read-only).
      kind: ``"shear"`` or ``"compression"``.
      metadata: ``# key: value`` lines as strings (material, temperature, stress_Pa, source ...);
        ``kind`` is kept in :attr:`kind`, not here.
      path: the file it was read from (``None`` when built in memory).
      notes: the free text ``#`` comments, in file order (a citation, for instance).
    """

    time: np.ndarray
    compliance: np.ndarray
    kind: str
    metadata: dict = dataclasses.field(default_factory=dict)
    path: Path | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        t = np.array(self.time, dtype=float)
        j = np.array(self.compliance, dtype=float)
        if t.ndim != 1 or t.shape != j.shape:
            raise CurveError(
                f"time and compliance must be 1-D of equal length, got {t.shape} and {j.shape}"
            )
        if self.kind not in KINDS:
            raise CurveError(f"kind must be one of {list(KINDS)}, got {self.kind!r}")
        _check_values(t, j, where=lambda i: f"point {i}", jname="compliance")
        _freeze(self, time=t, compliance=j)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    @property
    def label(self) -> str:
        """Short human name: the material (or file name) and the kind."""
        return f"{_name(self)}, {self.kind}"


def _freeze(curve, **arrays) -> None:
    """Store the arrays read-only and normalise metadata, notes and path (a frozen curve)."""
    for name, a in arrays.items():
        a.flags.writeable = False
        object.__setattr__(curve, name, a)
    object.__setattr__(curve, "metadata", {str(k): str(v) for k, v in curve.metadata.items()})
    object.__setattr__(curve, "notes", tuple(curve.notes))
    if curve.path is not None:
        object.__setattr__(curve, "path", Path(curve.path))


def _name(curve) -> str:
    return curve.metadata.get("material") or (curve.path.name if curve.path else "curve")


@dataclasses.dataclass(frozen=True, eq=False)
class HistoryCurve:
    """A strain curve under a stress that changes in time (creep then recovery, stepped loads).

    Attributes:
      time: s, ``(n,)``, strictly increasing, >= 0. strain: ``(n,)``, finite (it may fall:
        recovery). stress: Pa, ``(n,)``, finite, not all zero: the applied stress at the same
        times, read as piecewise linear between them (the history the fits superpose).
      kind, metadata, path, notes: as :class:`CreepCurve`.
    """

    time: np.ndarray
    strain: np.ndarray
    stress: np.ndarray
    kind: str
    metadata: dict = dataclasses.field(default_factory=dict)
    path: Path | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        t, e, s = (np.array(a, dtype=float) for a in (self.time, self.strain, self.stress))
        if t.ndim != 1 or t.shape != e.shape or t.shape != s.shape:
            raise CurveError(f"time, strain and stress must be 1-D of equal length, got {t.shape}")
        if self.kind not in KINDS:
            raise CurveError(f"kind must be one of {list(KINDS)}, got {self.kind!r}")
        _check_history(t, e, s, where=lambda i: f"point {i}")
        _freeze(self, time=t, strain=e, stress=s)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    @property
    def label(self) -> str:
        return f"{_name(self)}, {self.kind}, stress history"


def _check_history(t, strain, stress, where):
    _check_finite_times(t, strain, where, _STRAIN)
    bad = np.flatnonzero(~np.isfinite(stress))
    if bad.size:
        i = int(bad[0])
        raise CurveError(f"{where(i)}, column {_STRESS!r}: {float(stress[i])!r} is not finite")
    if not np.any(stress):
        raise CurveError(f"column {_STRESS!r} is zero everywhere: no load was applied")


def builtin_path(name: str = "peg1500") -> Path:
    """Path of a shipped curve (see :data:`BUILTIN`), via ``importlib.resources``."""
    if name not in BUILTIN:
        raise CurveError(f"no built-in curve {name!r}; available: {', '.join(sorted(BUILTIN))}")
    res = importlib.resources.files("fitting") / "data" / BUILTIN[name]
    return Path(str(res))


# --------------------------------------------------------------------------- checks


def _check_finite_times(t, j, where, jname):
    """At least 2 points; time and ``j`` finite; time >= 0 and strictly increasing."""
    if t.shape[0] < 2:
        raise CurveError(f"a creep curve needs at least 2 points, got {t.shape[0]}")

    def at(i, name):
        return f"{where(i)}, column {name!r}"

    for arr, name in ((t, _TIME), (j, jname)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            i = int(bad[0])
            raise CurveError(f"{at(i, name)}: {float(arr[i])!r} is not finite")
    bad = np.flatnonzero(t < 0)
    if bad.size:
        i = int(bad[0])
        raise CurveError(f"{at(i, _TIME)}: {float(t[i])!r} is negative (time runs from the load)")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise CurveError(
            f"{at(i, _TIME)}: {float(t[i])!r} is not greater than the previous "
            f"{float(t[i - 1])!r}; times must be strictly increasing (sort, drop duplicates)"
        )


def _check_values(t, j, where, jname):
    """Physical checks shared by the loader and the dataclass; ``where(i)`` names point i."""
    _check_finite_times(t, j, where, jname)

    def at(i, name):
        return f"{where(i)}, column {name!r}"

    bad = np.flatnonzero(j <= 0)
    if bad.size:
        i = int(bad[0])
        raise CurveError(
            f"{at(i, jname)}: {float(j[i])!r} must be > 0 (a creep compliance includes the "
            "instantaneous part J0 > 0; drop a zero reading taken before the load)"
        )
    q = max(1, t.shape[0] // 4)
    head, tail = float(np.mean(j[:q])), float(np.mean(j[-q:]))
    if tail < head:
        raise CurveError(
            f"column {jname!r} decreases overall (mean of the first {q} points {head:.4g}, of "
            f"the last {q} {tail:.4g}): a creep compliance grows with time. Is this a "
            "relaxation modulus (Pa) or a stress instead of a compliance (1/Pa)?"
        )


def _parse_stress(text: str, where: str) -> float:
    try:
        s = float(text)
    except ValueError:
        raise CurveError(f"{where}: stress_Pa = {text!r} is not a number") from None
    if not math.isfinite(s) or s <= 0:
        raise CurveError(f"{where}: stress_Pa = {text!r} must be finite and > 0 (Pa)")
    return s


# --------------------------------------------------------------------------- loader


def load_curve(
    path: str | Path, kind: str | None = None, stress_Pa: float | None = None
) -> CreepCurve | HistoryCurve:
    """Read a creep curve CSV (format in the module docstring).

    Args:
      path: the CSV file.
      kind: ``"shear"`` or ``"compression"`` when the file has no ``# kind:`` line; if both are
        given they must agree.
      stress_Pa: applied stress for a ``time_s,strain`` file that gives it neither as a column
        nor as metadata; must agree with the file's ``# stress_Pa:`` when both are given.
    Returns:
      :class:`CreepCurve` in compliance form (1/Pa); a :class:`HistoryCurve` (strain and
      stress) when a ``stress_Pa`` column changes in time (creep-recovery, stepped loads).
    Raises:
      CurveError: malformed or non-physical content; the message names the line and column.
    """
    path = Path(path)
    try:
        # utf-8-sig: a spreadsheet's "CSV UTF-8" export starts with a byte-order mark
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise CurveError(f"creep curve file {str(path)!r} does not exist") from None
    except UnicodeDecodeError as e:
        raise CurveError(f"{path}: not a UTF-8 text file ({e})") from None
    name = str(path)
    metadata: dict[str, str] = {}
    meta_line: dict[str, int] = {}
    notes: list[str] = []
    header: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            m = _META.match(body)
            if m:
                key, value = m.group(1), m.group(2)
                if key in metadata and metadata[key] != value:
                    raise CurveError(
                        f"{name}, line {lineno}: metadata {key!r} given twice "
                        f"({metadata[key]!r} on line {meta_line[key]}, now {value!r})"
                    )
                metadata[key], meta_line[key] = value, lineno
            elif body:
                notes.append(body)
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header = cells
            header_line = lineno
        else:
            rows.append((lineno, cells))
    if header is None:
        raise CurveError(f"{name}: no header line (expected 'time_s,compliance_per_Pa')")
    cols = _check_header(header, name, header_line)
    if not rows:
        raise CurveError(f"{name}: no data rows after the header on line {header_line}")

    data = {c: np.empty(len(rows)) for c in header}
    for r, (lineno, cells) in enumerate(rows):
        if len(cells) != len(header):
            raise CurveError(
                f"{name}, line {lineno}: {len(cells)} values, but the header has "
                f"{len(header)} columns ({','.join(header)})"
            )
        for c, cell in zip(header, cells, strict=True):
            try:
                data[c][r] = float(cell)
            except ValueError:
                raise CurveError(
                    f"{name}, line {lineno}, column {c!r}: {cell!r} is not a number"
                ) from None

    def where(i):
        return f"{name}, line {rows[i][0]}"

    # kind
    file_kind = metadata.pop("kind", None)
    if file_kind is not None and file_kind not in KINDS:
        raise CurveError(
            f"{name}, line {meta_line['kind']}: kind = {file_kind!r} is not one of {list(KINDS)}"
        )
    if kind is not None and kind not in KINDS:
        raise CurveError(f"kind = {kind!r} is not one of {list(KINDS)}")
    if file_kind and kind and file_kind != kind:
        raise CurveError(f"{name} says kind = {file_kind!r}, but kind = {kind!r} was asked for")
    kind = kind or file_kind
    if kind is None:
        raise CurveError(
            f"{name}: the kind of creep test is not given; add a line '# kind: shear' (J(t), "
            "shear creep) or '# kind: compression' (D(t), compression/tension creep), or pass "
            "kind=... (config key fit.kind)"
        )

    # stress (metadata, argument, column)
    meta_stress = None
    if "stress_Pa" in metadata:
        meta_stress = _parse_stress(metadata["stress_Pa"], f"{name}, line {meta_line['stress_Pa']}")
    if stress_Pa is not None:
        stress_Pa = _parse_stress(repr(stress_Pa), "argument")
        if meta_stress is not None and not math.isclose(stress_Pa, meta_stress, rel_tol=1e-12):
            raise CurveError(
                f"{name} says stress_Pa = {meta_stress!r}, but stress_Pa = {stress_Pa!r} was given"
            )
        meta_stress = stress_Pa
        metadata["stress_Pa"] = repr(stress_Pa)

    t = data[_TIME]
    if cols == _COMPLIANCE:
        j = data[_COMPLIANCE]
        _check_values(t, j, where, _COMPLIANCE)
    else:
        strain = data[_STRAIN]
        if _STRESS in data:
            if meta_stress is not None:
                raise CurveError(
                    f"{name}: the stress is given twice, as a 'stress_Pa' column and as "
                    "stress_Pa metadata (or argument); keep one"
                )
            stress = data[_STRESS]
            if np.any(stress != stress[0]):  # a stress history: strain and stress as given
                _check_history(t, strain, stress, where)
                return HistoryCurve(t, strain, stress, kind, metadata, path, tuple(notes))
            bad = np.flatnonzero(~(np.isfinite(stress) & (stress > 0)))
            if bad.size:
                i = int(bad[0])
                raise CurveError(
                    f"{where(i)}, column 'stress_Pa': {float(stress[i])!r} must be finite and > 0"
                )
        elif meta_stress is None:
            raise CurveError(
                f"{name}: a 'time_s,strain' curve needs the applied stress: add a 'stress_Pa' "
                "column or a line '# stress_Pa: VALUE', or pass stress_Pa=..."
            )
        else:
            stress = np.full_like(strain, meta_stress)
        _check_values(t, strain, where, _STRAIN)
        j = strain / stress
        _check_values(t, j, where, "strain / stress_Pa")
        metadata.setdefault("converted_from", "strain / stress_Pa")
    return CreepCurve(t, j, kind, metadata, path, tuple(notes))


def _check_header(header: list[str], name: str, lineno: int) -> str:
    """Return the compliance column form, ``compliance_per_Pa`` or ``strain``."""
    where = f"{name}, line {lineno} (header)"
    accepted = "'time_s,compliance_per_Pa' or 'time_s,strain[,stress_Pa]'"
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise CurveError(f"{where}: column {dup[0]!r} appears twice")
    known = {_TIME, _COMPLIANCE, _STRAIN, _STRESS}
    unknown = [c for c in header if c not in known]
    if unknown:
        raise CurveError(f"{where}: unknown column {unknown[0]!r}; expected {accepted}")
    if _TIME not in header:
        raise CurveError(f"{where}: missing column 'time_s'; expected {accepted}")
    if _COMPLIANCE in header and _STRAIN in header:
        raise CurveError(f"{where}: give either 'compliance_per_Pa' or 'strain', not both")
    if _COMPLIANCE in header:
        if _STRESS in header:
            raise CurveError(
                f"{where}: a 'stress_Pa' column goes with 'strain', not with 'compliance_per_Pa' "
                "(put the stress in a '# stress_Pa:' line instead)"
            )
        return _COMPLIANCE
    if _STRAIN in header:
        return _STRAIN
    raise CurveError(
        f"{where}: missing column 'compliance_per_Pa' (or 'strain' with the stress); "
        f"expected {accepted}"
    )


# --------------------------------------------------------------------------- writer


def save_curve(curve: CreepCurve, path: str | Path) -> Path:
    """Write ``curve`` as ``time_s,compliance_per_Pa`` CSV; numbers round-trip exactly.

    Notes are written first (as ``# text``), then ``# kind:`` and the metadata.
    Returns the path written.
    """
    path = Path(path)
    lines = [f"# {n}" for n in curve.notes]
    meta = {"kind": curve.kind, **curve.metadata}
    keys = [k for k in _META_ORDER if k in meta] + sorted(k for k in meta if k not in _META_ORDER)
    for k in keys:
        v = str(meta[k]).replace("\n", " ")
        lines.append(f"# {k}: {v}")
    lines.append(f"{_TIME},{_COMPLIANCE}")
    pairs = zip(curve.time.tolist(), curve.compliance.tolist(), strict=True)
    lines += [f"{t!r},{j!r}" for t, j in pairs]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
