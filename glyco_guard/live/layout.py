"""The operator's Foxglove layout for the live view, built with foxglove-sdk's layout types.

`python -m glyco_guard.live.layout [OUT]` writes config/foxglove_layout.json (import it in Foxglove:
Layouts → Import). Built in code rather than hand-edited so a renamed topic or field fails the
live-view test (every path must name a channel the view advertises) instead of a blank panel.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from perfusion_model.operating_point import P_G0_OPT, Q_GLC_REF

LAYOUT_FILE = Path(__file__).resolve().parents[2] / "config" / "foxglove_layout.json"


def build(namespace: str = "/perfusion") -> dict:
    import foxglove.layouts as fl

    ns = "/" + namespace.strip("/")
    live = "/glyco_guard/live"

    def plot(title, series, y_min=None):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label, enabled=True, timestamp_method="receiveTime",
                                 **({"line_style": "dashed"} if dashed else {}))
                   for v, label, dashed in series],
            show_legend=True, min_y_value=y_min))

    def item(content, proportion=1.0):
        return fl.SplitItem(proportion=proportion, content=content)

    def row(*panels):
        return fl.SplitContainer(direction="row", items=[item(p) for p in panels])

    content = fl.SplitContainer(direction="column", items=[
        item(row(
            plot(f"q_glc vs its bound ({Q_GLC_REF:g})", [(f"{ns}/q_glc.data", "q_glc", False),
                                               (f"{live}/limits.q_glc_max", "bound", True)]),
            plot(f"P_G0 % vs target ({P_G0_OPT:g} %)", [(f"{ns}/p_g0.data", "P_G0", False),
                                             (f"{live}/limits.p_g0_target", "target", True)]))),
        item(row(
            plot("u_desired vs u_applied", [(f"{ns}/u_desired.data", "u_desired", False),
                                            (f"{ns}/u_applied.position[1]", "u_applied", False)],
                 y_min=0.0),
            plot("theta (filter in force; adaptor requested)", [
                (f"{live}/filter.theta", "theta in force", False),
                (f"{live}/adaptor.theta", "theta requested", True)], y_min=0.0))),
        item(row(
            plot("adaptor window costs", [(f"{live}/adaptor.J_plus", "J+", False),
                                          (f"{live}/adaptor.J_minus", "J-", False),
                                          (f"{live}/adaptor.J_star", "J*", True),
                                          (f"{live}/adaptor.J_monitor", "J monitor", False)]),
            fl.StateTransitionsPanel(title="adaptor phase, filter fallback", config=fl.StateTransitionsConfig(
                paths=[fl.StateTransitionsSeries(value=f"{live}/adaptor.phase", label="phase"),
                       fl.StateTransitionsSeries(value=f"{live}/filter.fallback", label="fallback"),
                       fl.StateTransitionsSeries(value=f"{live}/filter.modified", label="modified")])))),
        item(row(
            fl.DiagnosticsSummaryPanel(title="diagnostics (fallbacks, rejections, foreign senders)",
                                       config=fl.DiagnosticsSummaryConfig(topic_to_render="/diagnostics")),
            fl.DiagnosticsDetailPanel(title="diagnostics detail",
                                      config=fl.DiagnosticsDetailConfig(topic_to_render="/diagnostics")),
            fl.RawMessagesPanel(title="filter record of the last sample",
                                config=fl.RawMessagesConfig(topic_path=f"{live}/filter")))),
    ])
    return json.loads(fl.Layout(content=content).to_json())


def topic_paths(layout) -> set[str]:
    """Every message path in a layout (values of 'value', 'topicPath', 'topicToRender')."""
    found = set()
    if isinstance(layout, dict):
        for k, v in layout.items():
            if k in ("value", "topicPath", "topicToRender") and isinstance(v, str):
                found.add(v)
            else:
                found |= topic_paths(v)
    elif isinstance(layout, list):
        for v in layout:
            found |= topic_paths(v)
    return found


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else LAYOUT_FILE
    out.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
