"""The time-lapse demo: the solar-position formula against known facts, and a quick run end to end (issue #18)."""

import json
import math
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from sparselight.experiments.timelapse import daylight_times, run_timelapse, solar_position

PARIS = (48.8566, 2.3522)


def _day(date, lat, lon, step_min=1):
    start = datetime.fromisoformat(date).replace(tzinfo=timezone.utc)
    times = [start + timedelta(minutes=m) for m in range(0, 24 * 60, step_min)]
    return times, [solar_position(t, lat, lon) for t in times]


def test_position_is_a_unit_vector_matching_its_angles():
    w, el, az = solar_position(datetime(2026, 4, 2, 8, 30, tzinfo=timezone.utc), *PARIS)
    assert np.linalg.norm(w) == pytest.approx(1.0)
    assert el == pytest.approx(np.degrees(np.arcsin(w[2])))
    assert az == pytest.approx(np.degrees(np.arctan2(w[0], w[1])) % 360)
    naive = solar_position(datetime(2026, 4, 2, 8, 30), *PARIS)[0]
    local = solar_position(datetime(2026, 4, 2, 10, 30, tzinfo=timezone(timedelta(hours=2))), *PARIS)[0]
    np.testing.assert_allclose(naive, w)
    np.testing.assert_allclose(local, w)


def test_solstice_noon_elevation_is_90_minus_latitude_plus_the_tilt():
    # Declination at the June solstice is the obliquity, 23.44°: noon elevation 90° − 48.86° + 23.44°.
    _, pos = _day("2026-06-21", *PARIS)
    noon = max(pos, key=lambda p: p[1])
    assert noon[1] == pytest.approx(90 - PARIS[0] + 23.44, abs=0.1)
    assert noon[2] == pytest.approx(180, abs=1.0)  # due south
    morning = [p for p in pos if 5 < p[1] < 20]
    assert all(0 < p[2] < 180 or 180 < p[2] < 360 for p in morning)
    # Southern hemisphere: the noon sun stands due north.
    _, pos = _day("2026-06-21", -33.87, 151.21)
    assert abs((max(pos, key=lambda p: p[1])[2] + 180) % 360 - 180) < 1.0


@pytest.mark.parametrize("date, eqtime_min", [("2026-11-03", 16.4), ("2026-02-11", -14.2)])
def test_solar_noon_moves_by_the_equation_of_time(date, eqtime_min):
    # At longitude 0 the sun culminates at 12:00 UTC minus the equation of time (its extremes,
    # +16.4 min in early November and −14.2 min in mid February).
    times, pos = _day(date, 0.0, 0.0)
    noon = times[int(np.argmax([p[1] for p in pos]))]
    minutes = noon.hour * 60 + noon.minute
    assert minutes == pytest.approx(12 * 60 - eqtime_min, abs=1.5)


def test_equinox_sun_at_the_equator_rises_east_and_culminates_overhead():
    _, pos = _day("2026-03-20", 0.0, 0.0)
    assert max(p[1] for p in pos) > 89.5
    rising = next(p for p in pos if p[1] > 0)
    assert rising[2] == pytest.approx(90, abs=1.0)


def test_daylight_times_stay_above_the_threshold():
    times = daylight_times("2026-06-21", *PARIS, 6, 10.0)
    elevations = [solar_position(t, *PARIS)[1] for t in times]
    assert len(times) == 6 and min(elevations) > 10 and times == sorted(times)
    assert elevations[0] == pytest.approx(elevations[-1], abs=1.0)  # spread symmetrically about noon
    with pytest.raises(ValueError, match="stays below"):
        daylight_times("2026-12-21", 80.0, 0.0, 4, 10.0)  # polar night


@pytest.mark.mitsuba
def test_quick_timelapse_recovers_the_sun_path(tmp_path):
    pytest.importorskip("mitsuba")
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    results = run_timelapse(out, quick=True, cache=tmp_path / "cache", n_workers=2, log=lambda msg: None)
    for name in ("report.md", "results.json", "sun_path.csv", "sun_path.png", "batch/frames.parquet"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "results.json").read_text())
    assert doc["failed"] == 0 and len(doc["frames"]) == 4
    errors = [f["sun_error_deg"] for f in doc["frames"]]
    assert all(math.isfinite(e) for e in errors)
    assert doc["sun_error_deg"]["median"] == pytest.approx(float(np.median(errors)))
    assert doc["sun_error_deg"]["worst"] == pytest.approx(max(errors))
    assert results["sun_error_deg"]["median"] < 5.0 and results["sun_error_deg"]["worst"] < 10.0
