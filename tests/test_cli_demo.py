"""``amrbridge demo``: the manoeuvres suit every drive; one quick run end to end with a plot."""

import json

import pytest

from amrbridge.cli import main
from amrbridge.cli.demo_cmd import GEOMETRY, demo_config_text, legs
from amrbridge.config import load_config_text


@pytest.mark.parametrize("drive", sorted(GEOMETRY))
def test_every_leg_is_feasible_for_its_drive(drive):
    model = load_config_text(demo_config_text(drive, "x", 7447)).drive.model
    plan = legs(model, 0.4, 1.0)
    assert len(plan) >= 6
    for name, twist, seconds in plan:
        assert model.infeasibility(twist) < 1e-9, (drive, name, twist)
        assert seconds > 0


def test_demo_runs_and_odometry_follows_truth(capsys, tmp_path):
    png = tmp_path / "demo.png"
    code = main(["demo", "--speed", "0.8", "--size", "0.4", "--plot", str(png)])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    summary = json.loads(out[-1])
    assert summary["legs"] == 10 and summary["drive"] == "differential"
    # encoder odometry vs the simulator's true wheel motion, compared once both are at rest
    assert summary["at_rest"] is True
    assert summary["final_error_m"] < 0.05
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
