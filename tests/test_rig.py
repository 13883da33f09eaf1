"""Reading and validating datasets: every error names the file, the field or row, and what was expected."""

import re
import shutil
from pathlib import Path

import pytest

from jaxchain import DatasetError, load_dataset, load_params, load_rig
from jaxchain.rig import DEFAULT_RIG_PATH


def _copy_rig(tmp_path: Path, edit=None) -> Path:
    d = tmp_path / "ds"
    d.mkdir()
    text = DEFAULT_RIG_PATH.read_text()
    if edit:
        text = edit(text)
    (d / "dataset.toml").write_text(text)
    return d


def test_builtin_rig_is_the_u_layout():
    rig = load_rig()
    assert rig.links == 540 and rig.pitch_m == 0.0335
    assert sum(s.length_m for s in rig.layout) == pytest.approx(rig.links * rig.pitch_m, abs=1e-3)
    assert [s.kind for s in rig.layout].count("bend") == 2
    assert rig.carry_length_m == pytest.approx(2 * 3.6354 + 1.5708)


@pytest.mark.parametrize("edit, where, expected", [
    (lambda t: t.replace('kind = "idler"', 'kind = "wheelie"'), r"\[\[layout\]\] #4\.kind", "unknown section kind"),
    (lambda t: t.replace("length_m = 3.6354", "length_m = 3.7", 1), r"\[\[layout\]\]\.length_m", "add up to"),
    (lambda t: t.replace("link_mass_kg = 0.034", "link_mass_kg = 0.0"), r"\[chain\]\.link_mass_kg", "positive"),
    (lambda t: t.replace("link_mass_kg = 0.034", "link_mass_kg = -1.0"), r"\[chain\]\.link_mass_kg", "positive"),
    (lambda t: t.replace("teeth = 12", "teeth = 5", 1), r"\[drive\]\.teeth", "at least 6 teeth"),
    (lambda t: t.replace("pitch_m = 0.0335", 'pitch_m = "a"'), r"\[chain\]\.pitch_m", "expected a number"),
    (lambda t: t.replace("[sensor]", "[sensorx]"), r"\[sensor\]", "missing"),
])
def test_bad_dataset_toml_is_named(tmp_path, edit, where, expected):
    d = _copy_rig(tmp_path, edit)
    with pytest.raises(DatasetError) as err:
        load_rig(d)
    msg = str(err.value)
    assert "dataset.toml" in msg and re.search(where, msg) and expected in msg, msg


def test_invalid_toml_is_named(tmp_path):
    d = _copy_rig(tmp_path, lambda t: t + "\n[[layout]\n")
    with pytest.raises(DatasetError, match=r"dataset\.toml, line 67, column 9: not valid TOML"):
        load_rig(d)


def _dataset(tmp_path: Path, shared_data: Path) -> Path:
    d = tmp_path / "ds"
    shutil.copytree(shared_data / "rig-baseline", d)
    return d


def test_run_whose_rail_has_no_friction_data(tmp_path, shared_data):
    d = _dataset(tmp_path, shared_data)
    runs = (d / "runs.csv").read_text().replace(",B,12", ",C,12", 1)
    (d / "runs.csv").write_text(runs)
    with pytest.raises(DatasetError, match=r"runs\.csv, column 'rail', row 11: rail 'C' has no friction data"):
        load_dataset(d)


def test_record_whose_time_is_not_increasing(tmp_path, shared_data):
    d = _dataset(tmp_path, shared_data)
    rec = d / "runs" / "v0.04_m10_A_z12.csv"
    lines = rec.read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    rec.write_text("\n".join(lines) + "\n")
    ds = load_dataset(d)
    with pytest.raises(DatasetError, match=r"v0\.04_m10_A_z12\.csv, column 'time_s', row 6: time not increasing"):
        ds.record("v0.04_m10_A_z12")


def test_missing_column_and_bad_number_are_named(tmp_path, shared_data):
    d = _dataset(tmp_path, shared_data)
    (d / "runs.csv").write_text("run_id,speed_m_s,load_kg,rail\nx,0.1,10,A\n")
    with pytest.raises(DatasetError, match=r"runs\.csv, header: missing column\(s\) \['teeth'\]"):
        load_dataset(d)
    (d / "runs.csv").write_text("run_id,speed_m_s,load_kg,rail,teeth\nv0.04_m10_A_z12,fast,10,A,12\n")
    with pytest.raises(DatasetError, match=r"column 'speed_m_s', row 1: expected a finite number, got 'fast'"):
        load_dataset(d)


def test_example_datasets_load(shared_data):
    for name in ("rig-baseline", "rig-example"):
        ds = load_dataset(shared_data / name)
        assert len(ds.runs) == 22 and ds.rig.sample_links == 3
        rec = ds.record(ds.runs[0].run_id)
        assert list(rec.columns) == ["time_s", "accel_m_s2"] and len(rec) > 1000
    truth = load_params(shared_data / "rig-baseline" / "truth.toml")
    assert truth.material.p1_N_per_m == pytest.approx(1.2e6)


def test_bad_params_file_is_named(tmp_path):
    f = tmp_path / "params.toml"
    f.write_text("[material]\np1_N_per_mm = 1200.0\n")
    with pytest.raises(DatasetError, match=r"params\.toml, \[material\] p2_N_per_mm: missing"):
        load_params(f)
