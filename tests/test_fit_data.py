"""Creep-curve files (fitting/data.py): the shipped PEG curve, both data forms, round-trip and
every validation error (each names the offending line or column)."""

import numpy as np
import pytest

from fitting.data import CreepCurve, CurveError, builtin_path, load_curve, save_curve

PEG = dict(J0=1.82e-5, J=(2.90e-5, 1.64e-5), tau=(441.70, 58.62), eta_N=2.17e8)


def write(tmp_path, text, name="c.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n1,1.5e-5\n2,1.8e-5\n"


# --------------------------------------------------------------------------- shipped data


def test_shipped_peg_curve_keeps_citation_and_kind():
    c = load_curve(builtin_path("peg1500"))
    assert c.kind == "compression"
    assert len(c) == 61 and c.time[0] == 0.0 and c.time[-1] == 3000.0
    assert any("Purwar, Padhye & Lim (1984)" in n for n in c.notes)
    assert any("not raw instrument data" in n for n in c.notes)
    assert "Purwar" in c.metadata["source"]
    assert c.metadata["material"].startswith("PEG 1500")
    # the file is the published six-element model, to its 7 printed digits
    t = c.time
    j = PEG["J0"] + t / PEG["eta_N"]
    for ji, ti in zip(PEG["J"], PEG["tau"], strict=True):
        j = j + ji * (1 - np.exp(-t / ti))
    np.testing.assert_allclose(c.compliance, j, rtol=2e-6)


def test_shipped_peg_numbers_equal_shared_reference():
    root = builtin_path().parents[2]
    cands = [d / "shared" / "data" / "peg1500_purwar1984.csv" for d in (root, root.parent)]
    shared = [c for c in cands if c.exists()]
    if not shared:
        pytest.skip("shared/data not present in this checkout")
    lines = [ln for ln in shared[0].read_text().splitlines() if ln and not ln.startswith("#")]
    ref = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    c = load_curve(builtin_path())
    np.testing.assert_array_equal(c.time, ref[:, 0])
    np.testing.assert_array_equal(c.compliance, ref[:, 1])


def test_no_margarine_curve_shipped():
    d = builtin_path().parent
    assert not [p for p in d.iterdir() if "margarine" in p.name.lower()]
    with pytest.raises(CurveError, match="no built-in curve 'margarine'"):
        builtin_path("margarine")


# --------------------------------------------------------------------------- forms


def test_compliance_form_metadata_and_notes(tmp_path):
    p = write(
        tmp_path,
        "# A free text note: with a colon later\n# kind: shear\n# material: butter\n"
        "# temperature: 10 C\n\ntime_s,compliance_per_Pa\n0,1e-5\n1,1.5e-5\n2,1.8e-5\n",
    )
    c = load_curve(p)
    assert c.kind == "shear" and c.path == p
    assert c.metadata == {"material": "butter", "temperature": "10 C"}
    assert c.notes == ("A free text note: with a colon later",)
    np.testing.assert_array_equal(c.compliance, [1e-5, 1.5e-5, 1.8e-5])
    assert not c.time.flags.writeable


def test_strain_with_stress_metadata(tmp_path):
    p = write(tmp_path, "# kind: compression\n# stress_Pa: 100\ntime_s,strain\n0,1e-3\n5,2e-3\n")
    c = load_curve(p)
    np.testing.assert_allclose(c.compliance, [1e-5, 2e-5])
    assert c.metadata["stress_Pa"] == "100"


def test_strain_with_stress_column(tmp_path):
    # a stress that changes between rows is a stress history (issue 16), not strain / stress
    # row by row: the fits superpose the law over it
    p = write(tmp_path, "time_s,strain,stress_Pa\n0,1e-3,100\n5,4e-3,200\n")
    c = load_curve(p, kind="shear")
    np.testing.assert_allclose(c.strain, [1e-3, 4e-3])
    np.testing.assert_allclose(c.stress, [100, 200])
    p = write(tmp_path, "time_s,strain,stress_Pa\n0,1e-3,100\n5,4e-3,100\n")
    np.testing.assert_allclose(load_curve(p, kind="shear").compliance, [1e-5, 4e-5])


def test_strain_with_stress_argument(tmp_path):
    p = write(tmp_path, "# kind: shear\ntime_s,strain\n0,1e-3\n5,2e-3\n")
    np.testing.assert_allclose(load_curve(p, stress_Pa=50.0).compliance, [2e-5, 4e-5])


def test_round_trip(tmp_path):
    p = write(tmp_path, "# kind: compression\n# stress_Pa: 300\ntime_s,strain\n0,1e-3\n7,3.3e-3\n")
    c = load_curve(p)
    q = save_curve(c, tmp_path / "out" / "c2.csv")
    c2 = load_curve(q)
    np.testing.assert_array_equal(c2.time, c.time)
    np.testing.assert_array_equal(c2.compliance, c.compliance)
    assert c2.kind == c.kind and c2.metadata == c.metadata and c2.notes == c.notes


def test_round_trip_shipped_and_in_memory(tmp_path):
    c = load_curve(builtin_path())
    c2 = load_curve(save_curve(c, tmp_path / "peg.csv"))
    np.testing.assert_array_equal(c2.compliance, c.compliance)
    assert c2.metadata == c.metadata and c2.notes == c.notes
    m = CreepCurve([0.0, 1.0 / 3.0], [1e-5, 1.1e-5 + 1e-21], "shear", {"material": "x"})
    m2 = load_curve(save_curve(m, tmp_path / "m.csv"))
    np.testing.assert_array_equal(m2.time, m.time)
    np.testing.assert_array_equal(m2.compliance, m.compliance)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "text, kwargs, match",
    [
        # kind
        ("time_s,compliance_per_Pa\n0,1e-5\n1,2e-5\n", {}, r"kind of creep test is not given"),
        ("# kind: tension\n" + GOOD.split("\n", 1)[1], {}, r"line 1: kind = 'tension'"),
        (GOOD, {"kind": "compression"}, r"says kind = 'shear'"),
        (GOOD, {"kind": "bulk"}, r"kind = 'bulk' is not one of"),
        # header / columns
        ("# kind: shear\n", {}, r"no header line"),
        ("# kind: shear\ntime_s,compliance_per_Pa\n", {}, r"no data rows"),
        (
            "# kind: shear\ntime,compliance_per_Pa\n0,1\n",
            {},
            r"line 2 \(header\): unknown column 'time'",
        ),
        ("# kind: shear\ncompliance_per_Pa\n1e-5\n", {}, r"missing column 'time_s'"),
        ("# kind: shear\ntime_s\n0\n1\n", {}, r"missing column 'compliance_per_Pa'"),
        ("# kind: shear\ntime_s,strain,compliance_per_Pa\n0,1,1\n", {}, r"not both"),
        ("# kind: shear\ntime_s,time_s\n0,1\n", {}, r"column 'time_s' appears twice"),
        ("# kind: shear\ntime_s,compliance_per_Pa,stress_Pa\n0,1,1\n", {}, r"goes with 'strain'"),
        # rows
        ("# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n1\n", {}, r"line 4: 1 values"),
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n1,abc\n",
            {},
            r"line 4, column 'compliance_per_Pa': 'abc'",
        ),
        ("# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n", {}, r"at least 2 points"),
        # time
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n2,2e-5\n1,3e-5\n",
            {},
            r"line 5, column 'time_s': 1.0 is not greater than the previous 2.0",
        ),
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n0,2e-5\n",
            {},
            r"line 4, column 'time_s': 0.0 is not greater",
        ),
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n-1,1e-5\n2,2e-5\n",
            {},
            r"line 3, column 'time_s': -1.0 is negative",
        ),
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\nnan,2e-5\n",
            {},
            r"line 4, column 'time_s': nan is not finite",
        ),
        # values
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n1,-2e-5\n",
            {},
            r"line 4, column 'compliance_per_Pa': -2e-05 must be > 0",
        ),
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n1,inf\n",
            {},
            r"line 4, column 'compliance_per_Pa': inf is not finite",
        ),
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,0\n1,1e-5\n",
            {},
            r"line 3, column 'compliance_per_Pa': 0.0 must be > 0",
        ),
        (
            "# kind: shear\ntime_s,strain\n0,1e-3\n1,-1e-3\n",
            {"stress_Pa": 10.0},
            r"line 4, column 'strain': -0.001 must be > 0",
        ),
        # decreasing overall: a modulus, not a compliance
        (
            "# kind: shear\ntime_s,compliance_per_Pa\n0,5e4\n1,4e4\n2,3e4\n3,2e4\n",
            {},
            r"decreases overall.*relaxation modulus",
        ),
        # stress
        ("# kind: shear\ntime_s,strain\n0,1e-3\n1,2e-3\n", {}, r"needs the applied stress"),
        (
            "# kind: shear\n# stress_Pa: 0\ntime_s,strain\n0,1e-3\n1,2e-3\n",
            {},
            r"line 2: stress_Pa = '0' must be finite and > 0",
        ),
        (
            "# kind: shear\n# stress_Pa: -5\ntime_s,strain\n0,1e-3\n1,2e-3\n",
            {},
            r"line 2: stress_Pa = '-5'",
        ),
        (
            "# kind: shear\n# stress_Pa: lots\ntime_s,strain\n0,1e-3\n1,2e-3\n",
            {},
            r"line 2: stress_Pa = 'lots' is not a number",
        ),
        (
            "# kind: shear\ntime_s,strain,stress_Pa\n0,1e-3,0\n1,2e-3,0\n",
            {},
            r"line 3, column 'stress_Pa': 0.0 must be finite and > 0",
        ),
        (
            "# kind: shear\n# stress_Pa: 10\ntime_s,strain,stress_Pa\n0,1e-3,10\n1,2e-3,10\n",
            {},
            r"stress is given twice",
        ),
        (
            "# kind: shear\n# stress_Pa: 10\ntime_s,strain\n0,1e-3\n1,2e-3\n",
            {"stress_Pa": 20.0},
            r"says stress_Pa = 10.0",
        ),
        (GOOD, {"stress_Pa": -1.0}, r"argument: stress_Pa = '-1.0' must be finite and > 0"),
        # metadata given twice with different values
        (
            "# kind: shear\n# material: a\n# material: b\n" + GOOD.split("\n", 1)[1],
            {},
            r"line 3: metadata 'material' given twice",
        ),
    ],
)
def test_validation_errors(tmp_path, text, kwargs, match):
    with pytest.raises(CurveError, match=match):
        load_curve(write(tmp_path, text), **kwargs)


def test_missing_file_and_error_names_file(tmp_path):
    with pytest.raises(CurveError, match="does not exist"):
        load_curve(tmp_path / "nope.csv")
    p = write(tmp_path, "# kind: shear\ntime_s,compliance_per_Pa\n0,1e-5\n1,abc\n", "named.csv")
    with pytest.raises(CurveError, match="named.csv"):
        load_curve(p)


def test_noisy_but_growing_curve_is_accepted(tmp_path):
    rows = "\n".join(f"{t},{1e-5 * (1 + 0.1 * t) * (1.02 if t % 2 else 0.98)}" for t in range(8))
    c = load_curve(write(tmp_path, "# kind: shear\ntime_s,compliance_per_Pa\n" + rows + "\n"))
    assert len(c) == 8


def test_dataclass_checks_in_memory():
    with pytest.raises(CurveError, match="kind must be one of"):
        CreepCurve([0, 1], [1e-5, 2e-5], "tension")
    with pytest.raises(CurveError, match="point 1, column 'time_s'"):
        CreepCurve([1, 1], [1e-5, 2e-5], "shear")
    with pytest.raises(CurveError, match="equal length"):
        CreepCurve([0, 1, 2], [1e-5, 2e-5], "shear")


@pytest.mark.parametrize(
    "bom, newline", [(True, "\n"), (False, "\r\n"), (True, "\r\n")], ids=["bom", "crlf", "both"]
)
def test_spreadsheet_csv_bom_and_crlf(tmp_path, bom, newline):
    # a spreadsheet's "CSV UTF-8" export: a byte-order mark before the first line, CRLF ends;
    # the curve must read exactly as the plain file does (same kind, numbers and metadata)
    text = "# kind: compression\n# material: PEG\ntime_s,compliance_per_Pa\n0,1e-5\n1,1.5e-5\n"
    data = (b"\xef\xbb\xbf" if bom else b"") + text.replace("\n", newline).encode()
    p = tmp_path / "sheet.csv"
    p.write_bytes(data)
    c = load_curve(p)
    plain = load_curve(write(tmp_path, text, "plain.csv"))
    assert c.kind == "compression" and c.metadata == plain.metadata == {"material": "PEG"}
    np.testing.assert_array_equal(c.time, plain.time)
    np.testing.assert_array_equal(c.compliance, plain.compliance)


# --------------------------------------------------------------------------- stress histories


def test_a_stress_that_changes_in_time_gives_a_history_curve(tmp_path):
    """creep then recovery: the strain falls after unloading; zero stress is allowed there."""
    rows = "0,0,0\n1,2e-3,100\n5,2.4e-3,100\n6,0.8e-3,0\n10,0.5e-3,0\n"
    c = load_curve(write(tmp_path, "# kind: compression\ntime_s,strain,stress_Pa\n" + rows))
    assert type(c).__name__ == "HistoryCurve"
    np.testing.assert_array_equal(c.stress, [0, 100, 100, 0, 0])
    np.testing.assert_array_equal(c.strain, [0, 2e-3, 2.4e-3, 0.8e-3, 0.5e-3])
    # a constant stress column stays a compliance curve, as before
    held = load_curve(write(tmp_path, "# kind: shear\ntime_s,strain,stress_Pa\n0,1,2\n1,2,2\n"))
    assert isinstance(held, CreepCurve) and held.compliance[1] == 1.0


def test_bad_stress_history_names_the_line(tmp_path):
    text = "# kind: shear\ntime_s,strain,stress_Pa\n0,0,0\n1,1e-3,nan\n2,1e-3,5\n"
    with pytest.raises(CurveError, match=r"line 4, column 'stress_Pa': nan is not finite"):
        load_curve(write(tmp_path, text))
    text = "# kind: shear\ntime_s,strain,stress_Pa\n0,0,0\n1,1e-3,5\n1,1e-3,0\n"
    with pytest.raises(CurveError, match=r"line 5, column 'time_s'.*strictly increasing"):
        load_curve(write(tmp_path, text))
