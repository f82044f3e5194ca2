"""Exercise checkers: right answers pass, wrong ones do not, expected values come from data."""

import pytest

from oawam_lite.exercises import check
from oawam_lite.paper import TABLES, oawam_row, paper_table


def test_checker_accepts_right_and_rejects_wrong(capsys):
    assert check("00.slot_dim", 320)
    assert not check("00.slot_dim", 300)
    assert check("00.geo_avg", 84.3)
    assert not check("00.geo_avg", 83.9)
    assert check("00.worst_axis", "Noise")
    assert not check("00.worst_axis", "camera")
    assert not check("00.n_slots", None)
    assert "not yet" in capsys.readouterr().out


def test_unknown_exercise():
    with pytest.raises(ValueError, match="unknown exercise"):
        check("00.nope", 1)


def test_paper_tables_load_and_are_labelled():
    for name in TABLES:
        df = paper_table(name)
        assert len(df) > 0 and df.attrs["source"].startswith("paper")
    r = oawam_row("libero_plus")
    assert abs((r.camera + r.robot + r.layout) / 3 - r.geo_avg) < 0.06  # the transcription is self-consistent
    with pytest.raises(ValueError, match="Did you mean"):
        paper_table("libero_pluss")
