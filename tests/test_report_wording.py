"""The demo report's prose names the lengths the run played, from its config, not the paper's figures by hand."""

from __future__ import annotations

from typing import Any

from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.demo.report import observation_lines


def _observations(per_stroke: bool) -> dict[str, Any]:
    """Observations as `analysis.observations` writes them (the paper's keys), torque not holding, no complete
    demonstrations near the lengths: every branch that names a length is taken."""
    return {"angle_aligned": "phase", "angle_ratio": 0.1, "angle_holds": True, "angle_rms_diff": [0.01] * 6,
            "angle_stroke_amplitude": [0.2] * 6, "strokes_480": 3, "strokes_530": 4, "angle_shape_ratio": 0.05,
            "demo_angle_ratio": 0.08, "demo_angle_shape_ratio": 0.04, "torque_per_stroke": per_stroke,
            "tau1_amp_strokes_480": [1.0, 1.1], "tau1_amp_strokes_530": [1.2, 1.3], "tau1_amp_480": 1.0,
            "tau1_amp_530": 1.2, "tau1_mean_480": 0.5, "tau1_mean_530": 0.6, "torque_holds": False,
            "force_mean_480": 8.0, "force_mean_530": 9.0, "stroke_frequency_480": 0.09,
            "stroke_frequency_530": 0.1, "demo_tau1_amp_480": None, "demo_tau1_amp_530": None,
            "first_contact_480": 17.0, "first_contact_530": 9.0, "demo_lengths": [0.46, 0.55]}


def test_the_observations_name_the_configured_lengths() -> None:
    cfg = DemoConfig.quick().model_copy(update={"play_lengths": (0.47, 0.52)})
    for per_stroke in (True, False):
        text = "\n".join(observation_lines(_observations(per_stroke), None, cfg))  # type: ignore[arg-type]
        assert "470 mm" in text and "520 mm" in text and "480" not in text and "530" not in text, text
        assert "larger at 470 mm than at 520 mm" in text and "pad force 8.0 N at 470 mm against 9.0 N at 520 mm" in text
