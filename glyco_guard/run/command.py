"""`glyco-guard run`: the scenario over ROS 2, every node its own OS process (no ros2 launch needed).

Four steps, a module each: plan.py (checked config, --out, the run's ROS_DOMAIN_ID and key, the merged
parameter file DIR/params.yaml; refusals before any process exists), children.py (perfusion_sim,
controller, safety_filter, margin_adaptor and audit_recorder, their logs in DIR/logs; restarted when
they die), supervise.py (the supervisor's node: wait until every subscription is matched
(ready.py), start the plant, run the scenario's events and ticks, stop the children) and finish.py
(summary.json with `status` and `errors`, always, and the console's last line stating the outcome).
"""
from __future__ import annotations

import argparse

from glyco_guard.live import view as live_view
from glyco_guard.run import controller_naming, multihost, plant_option
from glyco_guard.run.finish import finish
from glyco_guard.run.plan import make_plan
from glyco_guard.run.supervise import supervise
from glyco_guard.params.config import DEFAULT_SCENARIO
from glyco_ros.exit_codes import EXIT_USAGE, epilog
from glyco_ros.graph_topics import U_DESIRED_TYPES
from glyco_ros.param_table import MODE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario file config/<name>.yaml")
    parser.add_argument("--config", action="append", default=[], help="extra parameter file(s)")
    parser.add_argument("--samples", type=int, default=None, help="override the scenario's samples")
    parser.add_argument("--seed", type=int, default=None, help="override the seed")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="resume the stopped run in DIR: same command, the adaptor from its state, "
                             "the plant from the next sample (into DIR/resume.<n>/)")
    parser.add_argument("--out", required=False,
                        help="output folder: new or empty (a caller's run.log is allowed)")
    parser.add_argument("--force", action="store_true",
                        help="use a non-empty --out: a previous run's artefacts there are removed, "
                             "other files are left alone")
    parser.add_argument("--domain", type=int, default=None, metavar="D",
                        help="ROS_DOMAIN_ID of the run (default: $ROS_DOMAIN_ID, else a free one)")
    parser.add_argument("--mode", choices=MODE.choices, default=MODE.default)
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="realtime: wall seconds per plant second (e.g. 0.001)")
    parser.add_argument("--no-record", action="store_true", help="do not start the audit recorder")
    parser.add_argument("--controller-cmd", default=None,
                        help="replace our controller: a command line started instead (it gets the same "
                             "--ros-args: params file, and -r __node:= -r __ns:= making it the "
                             "--controller-node)")
    parser.add_argument("--controller-remap", action="append", default=[],
                        help="topic remap for the replacement controller, e.g. my_command:=u_desired")
    parser.add_argument("--controller-type", choices=tuple(t.rsplit("/", 1)[-1] for t in U_DESIRED_TYPES),
                        default=None,
                        help="the type of the controller's u_desired: Float64 (data; the default) or "
                             "Float64MultiArray (data[0]), unstamped, paired by arrival; JointState, "
                             "stamped (the measurement's header.stamp, or a 'sample' entry; u_desired "
                             "by name), paired exactly (the filter's u_desired_type; the recorder and "
                             "readiness use it)")
    parser.add_argument("--answer-settle", type=float, default=None, metavar="S",
                        help="unstamped answers: after each measurement wait S seconds and use the "
                             "newest answer (a controller on a timer: >= 2 of its periods; the "
                             "filter's answer_settle_s)")
    controller_naming.add_argument(parser)
    parser.add_argument("--compare-inprocess", action="store_true",
                        help="also run the in-process loop and report equivalence_max_abs_diff")
    parser.add_argument("--respawn-limit", type=int, default=3,
                        help="restarts allowed per node (not the plant) before the run fails; 0 = none")
    parser.add_argument("--tick-timeout", type=float, default=1.0,
                        help="lockstep: seconds to wait for the adaptor's status before ticking anyway")
    parser.add_argument("--progress-every", type=int, default=100, metavar="N",
                        help="print a progress line every N samples (and at the end)")
    parser.add_argument("--quiet", action="store_true")
    multihost.add_arguments(parser)
    plant_option.add_arguments(parser)
    live_view.add_arguments(parser)
    parser.epilog = epilog()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.error = lambda message: parser.exit(   # bad usage: EX_USAGE, as the epilog says
        EXIT_USAGE, f"{parser.format_usage()}{parser.prog}: error: {message}\n")


def run(args) -> int:
    plan = make_plan(args)
    if isinstance(plan, int):      # refused: the reason is printed
        return plan
    return finish(plan, supervise(plan))
