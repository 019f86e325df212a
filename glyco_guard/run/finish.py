"""`glyco-guard run`, step 4: summary.json, trajectory.csv and the console's last line.

Always written, also after SIGINT/SIGTERM, a node death or a stall: `status` (ok | degraded | failed)
and `errors` (node, sample, time, reason). The plant's record of what it applied is checked against
the filter's answers (a disagreement fails the run), and a disk that fills up during the run still
gets its summary: the space reserved at the start is freed for it.
"""
from __future__ import annotations

import json
import sys

from glyco_guard.run import multihost, summary as run_summary
from glyco_guard.run.plan import RunPlan
from glyco_guard.run.record import error
from glyco_guard.run.supervise import Outcome
from glyco_ros.exit_codes import EXIT_FAILED, exit_for_status


def finish(plan: RunPlan, outcome: Outcome) -> int:
    """Write what the run did; returns its exit code (glyco_ros/exit_codes.py: 0 ok, 1 degraded
    (completed with warnings or named errors), 2 failed, or the signal's / a usage code)."""
    summary = _summary(plan, outcome)
    _write_results(plan, outcome, summary)
    _status(plan, outcome, summary)
    return _write_summary(plan, outcome, summary)


def _summary(plan: RunPlan, outcome: Outcome) -> dict:
    """summary.json's content from the record, the nodes' results and the plan."""
    record, args = plan.record, plan.args
    if outcome.failed is not None:
        record.errors.insert(0, outcome.failed)
    from_bag = run_summary.fill_missed_measurements(record, record.bags) if plan.records_here else []
    summary = run_summary.summarise(record, outcome.results, plan.gen, args, outcome.wall_s, plan.events)
    summary.update(outcome.cpu)
    outcome.watch.announce(summary["type_conflicts"])     # those only the recorder saw, on the console too
    if from_bag:
        summary["measurements_from_bag"] = from_bag
    mismatch = run_summary.input_check_error(summary)
    if mismatch is not None:     # the plant's record disagrees with the filter's: the run fails
        record.errors.insert(int(outcome.failed is not None), mismatch)
        outcome.failed = outcome.failed or mismatch
    summary["command"] = plan.command
    summary["adaptor"] = plan.gen["adaptor"]
    summary["first_sample"] = getattr(args, "first_sample", 0)
    if args.resume:
        summary["resumed_from"] = str(args.resume)
        summary["resume_sources"] = plan.resume.sources
    summary["ros_domain_id"] = outcome.domain
    summary["message_auth"] = plan.run_key.describe
    summary.update(multihost.summary_part(record, plan.names, plan.remote, plan.disc, plan.out))
    if outcome.drained is not None:
        summary["recorder_drain"] = outcome.drained
        if outcome.drained["error"]:
            record.errors.append(error("audit_recorder", None, outcome.drained["error"]))
    return summary


def _write_results(plan: RunPlan, outcome: Outcome, summary: dict) -> None:
    """trajectory.csv and the summary's figures (finish_summary); a full disk frees the reserve."""
    record, args, out = plan.record, plan.args, plan.out
    try:
        run_summary.finish_summary(summary, record, plan.cfg, plan.gen, args, out, outcome.wall_s,
                                   outcome.exit_code, outcome.failed)
    except OSError as exc:      # a full disk: free the reserve, so that the results still fit
        record.errors.append(error("glyco_guard", None, f"the disk filled up: {exc}; "
                                   "results written into the space reserved at the start"))
        plan.reserve.unlink(missing_ok=True)
        try:
            run_summary.finish_summary(summary, record, plan.cfg, plan.gen, args, out, outcome.wall_s,
                                       EXIT_FAILED, outcome.failed)
        except OSError as exc2:
            record.errors.append(error("glyco_guard", None, f"cannot write results: {exc2}"))
            outcome.exit_code = outcome.exit_code or EXIT_FAILED
    if not record.samples.flush_held():      # a full disk even after the reserve was freed
        record.errors.append(error("glyco_guard", None, f"{record.samples.error}: the lines from "
                                   "then on are in this summary, not in samples.jsonl"))
    record.samples.close()


def _status(plan: RunPlan, outcome: Outcome, summary: dict) -> None:
    """errors, warnings and the status: failed, degraded (errors or warnings) or ok."""
    record, resume = plan.record, plan.resume
    summary["errors"] = record.errors
    summary["warnings"] = run_summary.warnings(summary)
    if plan.args.resume and resume.sources.get("killed_part"):
        summary["warnings"].append(
            f"glyco_guard: resumed at sample {resume.first_sample} a run whose supervisor was killed "
            f"(no summary.json in {resume.sources['killed_part']}): the plant restarted from its "
            "recorded state"
            + (f"; samples {resume.sources['superseded_samples']} of the killed part superseded"
               if resume.sources.get("superseded_samples") else ""))
    summary["status"] = "failed" if outcome.failed is not None or outcome.exit_code else \
        ("degraded" if record.errors or summary["warnings"] else "ok")


def _write_summary(plan: RunPlan, outcome: Outcome, summary: dict) -> int:
    """summary.json (into the reserve if the disk is full), then the console's lines."""
    record, out = plan.record, plan.out
    text = json.dumps(summary, indent=2, default=run_summary.json_default) + "\n"
    try:
        try:
            (out / "summary.json").write_text(text)
        except OSError:
            plan.reserve.unlink(missing_ok=True)
            (out / "summary.json").write_text(text)
        wrote = f"wrote {out}"
    except OSError as exc:
        wrote = f"could not write {out / 'summary.json'}: {exc.strerror}"
        outcome.exit_code = outcome.exit_code or EXIT_FAILED
    plan.reserve.unlink(missing_ok=True)
    for err in record.errors:
        print(f"glyco-guard run: {err['node']} (sample {err['sample']}): {err['reason']}", file=sys.stderr)
    first = f"; first reason: {record.errors[0]['node']}: {record.errors[0]['reason']}" \
        if record.errors else ""
    print(f"glyco-guard run: {summary['status'].upper()}: {summary['samples']} samples in {outcome.wall_s:.1f} s, "
          f"{summary['missed_steps']} missed steps, {summary['fallbacks']} fallbacks; {wrote}{first}",
          flush=True)
    return outcome.exit_code or exit_for_status(summary["status"])
