"""The case study with the paper's uncertainty exactly as printed (scenario `paper-literal`).

Same run and analysis as `glyco_guard.experiments.paper`; only the scenario file differs
(config/paper_literal.yaml: nothing calibrated).
"""
from __future__ import annotations

from glyco_guard.experiments import paper

SCENARIO = "paper-literal"


def add_arguments(parser) -> None:
    paper.add_arguments(parser)


def analyse(out, cfg, seed, trajectory, adaptor_history, wall_s, source, **kw):
    return paper.analyse(out, cfg, seed, trajectory, adaptor_history, wall_s, source,
                         scenario=kw.pop("scenario", SCENARIO), **kw)


def run(args) -> int:
    return paper.run_scenario(args, SCENARIO)
