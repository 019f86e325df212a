"""The campaign's cheaper plant kernel (the RK4 step compiled to C) changes no number."""
from __future__ import annotations

import numpy as np

from glyco_guard.experiments.case_study import scenario_config
from glyco_guard.experiments.scenario_loop import build_loop


def test_compiled_plant_step_gives_bit_identical_closed_loop_runs():
    cfg = scenario_config("paper-robust")
    cfg["safety_filter"]["deadline_ms"] = 60000.0        # no wall-clock fallbacks: repeatable
    runs = {}
    for compiled in (False, True):
        loop = build_loop(cfg, 5, compile_plant=compiled)
        assert (type(loop.plant._rk4).__name__ == "Function") and \
            (loop.plant._rk4.name() == "plant_rk4")
        runs[compiled] = (loop.run(60).arrays(), loop.adaptor.history, loop.plant._rk4.is_a("External"))
    (a, ha, ext_a), (b, hb, ext_b) = runs[False], runs[True]
    assert not ext_a and ext_b                            # the VM step, then the compiled one
    for key in a:
        if key != "solve_ms":                             # wall clock
            assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key
    assert ha == hb
