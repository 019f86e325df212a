"""The open-loop-vs-feedback experiment end to end through the command line."""
import json

import pytest

from glyco_guard.cli import main


@pytest.mark.slow
def test_openloop_vs_feedback_summary_and_figures(tmp_path):
    assert main(["experiment", "openloop-vs-feedback", "--out", str(tmp_path), "--samples", "200"]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("q_glc_at_u0", "p_g0_at_u0", "feedback_minutes_to_band", "openloop_minutes_to_band",
                "cost_feedback_input_uncertainty", "cost_openloop_input_uncertainty"):
        assert key in s
    assert abs(s["q_glc_at_u0"] - 1.67) / 1.67 < 0.01
    assert s["feedback_minutes_to_band"] <= 50
    assert s["openloop_minutes_to_band"] > 4 * s["feedback_minutes_to_band"]
    assert s["cost_openloop_input_uncertainty"] > s["cost_feedback_input_uncertainty"]
    assert (tmp_path / "fig7_openloop_vs_feedback_noise_free.png").stat().st_size > 10_000
    assert "| open loop" in (tmp_path / "report.md").read_text()


def test_cli_help_on_every_subcommand(capsys):
    import pytest
    for argv in (["--help"], ["experiment", "--help"], ["experiment", "openloop-vs-feedback", "--help"],
                 ["bag", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
        assert "usage" in capsys.readouterr().out
