"""The case study with the issue #14 method options (scenario `paper-robust`, config/paper_robust.yaml):
FDSA that leaves the boundary, a CUSUM monitor with a stated false-alarm rate, the filter's one-step
mismatch estimate, and this plant's ceiling computed on the same samples. Same run and analysis as
`glyco_guard.experiments.paper`."""
from __future__ import annotations

from glyco_guard.experiments import paper

SCENARIO = "paper-robust"


def add_arguments(parser) -> None:
    paper.add_arguments(parser)


def analyse(out, cfg, seed, trajectory, adaptor_history, wall_s, source, **kw):
    return paper.analyse(out, cfg, seed, trajectory, adaptor_history, wall_s, source,
                         scenario=kw.pop("scenario", SCENARIO), **kw)


def run(args) -> int:
    return paper.run_scenario(args, SCENARIO)
