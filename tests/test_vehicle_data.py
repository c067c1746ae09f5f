"""The vehicle file: loads, and refuses bad data naming the field."""

import importlib.metadata
import json
import math
import re

import pytest

from link.errors import DataFileError
from link.model.vehicle import DEFAULT_VEHICLE_FILE, load_vehicle


def test_packaged_vehicle_loads_with_si_units():
    v = load_vehicle()
    assert v.mass_kg == 669.0
    assert math.isclose(v.alpha0_rad, math.radians(5.0))
    assert 0.039 < v.density_kg_m3 < 0.041          # ICAO 1993 at 25 km: 0.04008
    assert v.cl_alpha.shape == (2, 3)
    assert math.isclose(v.wing_x_travel_m, 0.3, rel_tol=1e-12)   # 0.3 m extension at 45 deg


def _write_variant(tmp_path, pattern, replacement):
    text = DEFAULT_VEHICLE_FILE.read_text()
    new, n = re.subn(pattern, replacement, text, count=1, flags=re.M)
    assert n == 1
    path = tmp_path / "vehicle.toml"
    path.write_text(new)
    return path


@pytest.mark.parametrize("pattern, replacement, field, words", [
    (r"^total_kg = .*$", "", "mass.total_kg", "missing"),
    (r'total_kg = \{ value = 669.0, unit = '
     r'"kg"', 'total_kg = { value = 669.0, unit = '
                                                  '"lb"', "mass.total_kg", "unit"),
    (r"total_kg = \{ value = 669.0", "total_kg = { value = nan", "mass.total_kg", "not finite"),
    (r"total_kg = \{ value = 669.0", "total_kg = { value = -3.0", "mass.total_kg", "outside"),
    (r"s0_m2 = \{ value = 0.837", 's0_m2 = { value = "big"', "reference.s0_m2", "number"),
    (r"cl_alpha = \{ value = \[\[0.0, 0.73175, 0.0\], ", "cl_alpha = { value = [", "aero.cl_alpha", "2x3"),
    (r"span_max_m = \{ value = 2.1", "span_max_m = { value = 1.0", "wing.span_max_m", "larger"),
])
def test_bad_field_is_named(tmp_path, pattern, replacement, field, words):
    path = _write_variant(tmp_path, pattern, replacement)
    with pytest.raises(DataFileError) as err:
        load_vehicle(path)
    assert err.value.field == field
    assert words in str(err.value)


def test_syntax_error_and_missing_file(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text("schema = 1\n[mass\n")
    with pytest.raises(DataFileError, match="syntax"):
        load_vehicle(bad)
    with pytest.raises(DataFileError, match="no such file"):
        load_vehicle(tmp_path / "absent.toml")
    bad.write_bytes(b"\x1f\x8b schema = 1\n")            # found by hmw fuzz: not UTF-8 at all
    with pytest.raises(DataFileError, match="encoding"):
        load_vehicle(bad)


def test_the_air_density_is_ambiances_memoised_or_not(tmp_path, monkeypatch):
    """load_vehicle's density is ambiance's US Standard Atmosphere 1976 value, read from the
    memo when there is one, recomputed when the memo is missing or damaged."""
    from ambiance import Atmosphere

    import link.model.vehicle as vd

    monkeypatch.setattr(vd, "_ATMOSPHERE_MEMO", tmp_path / "atmosphere.json")
    want = float(Atmosphere(25_000.0).density[0])
    assert vd.air_density(25_000.0) == want                       # computed, then memoised
    assert json.loads((tmp_path / "atmosphere.json").read_text()) == {
        f"ambiance {importlib.metadata.version('ambiance')}: 25000.0": want}
    (tmp_path / "atmosphere.json").write_text("{not json")
    assert vd.air_density(25_000.0) == want                       # a damaged memo: recomputed
    assert vd.air_density(30_000.0) == float(Atmosphere(30_000.0).density[0])
