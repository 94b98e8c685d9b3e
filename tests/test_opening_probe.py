"""The opening probe (sim/opening_probe.py): the map's memory of a door, drift-free, is conservative but open."""

import math

import numpy as np
import pytest

from sim.opening_probe import read_opening, survey


def test_a_door_is_remembered_inside_its_true_edges_and_still_open() -> None:
    # Three wall positions against the re-centring (every 0.3 m), the body a little off the door's axis.
    inside = survey(1.1, walls_m=(2.8, 2.95, 3.1), offsets_m=(-0.05, 0.05))
    assert not any(math.isnan(v) for v in inside.flat)  # both edges remembered at every distance
    assert inside.min() > 0.0  # never outside the true edge: the body is never let nearer than it is
    assert (1.1 - inside.sum(axis=2)).min() > 0.6  # the bins narrow the opening, they do not close it


def test_distances_must_decrease() -> None:
    with pytest.raises(ValueError, match="decrease"):
        read_opening(1.1, 3.0, 0.0, 1, distances_m=(0.2, 0.8))


def test_the_runner_prints_the_survey_and_refuses_bad_input(tmp_path, capsys, monkeypatch) -> None:
    from sim import scenarios

    surveyed: list[float] = []

    def fake_survey(width_m, config=None):
        surveyed.append(width_m)
        return np.full((2, 5, 2), 0.1)

    monkeypatch.setattr(scenarios, "survey", fake_survey)
    assert scenarios.main(["opening", "--width", "1.2"]) == 0
    out = capsys.readouterr().out
    assert surveyed == [1.2] and "door 1.20 m" in out and "opening read 1.00 m" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("[occupancy]\nn_psi = 2\n", encoding="utf-8")
    assert scenarios.main(["opening", "--config", str(bad)]) == 78
    assert any(line.startswith(f"{bad}: occupancy.n_psi") for line in capsys.readouterr().err.splitlines())
    with pytest.raises(SystemExit):
        scenarios.main(["opening", "--width", "0"])
