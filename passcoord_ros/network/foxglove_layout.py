"""A Foxglove layout for a run: each agent's y against y*, lambda, the max error, the log.

The message paths follow the topics' layouts (:data:`core.wire.TELEMETRY_FIELDS` for
``<ns>/agent_<i>/telemetry``, ``<ns>/y_star`` in the order of the agent ids, ``<ns>/max_error``).
``config/foxglove/passcoord.json`` is this layout for ``config/inventory.yaml``; for another
scenario::

    python -m passcoord_ros.network.foxglove_layout SCENARIO > my_layout.json
"""
from __future__ import annotations

import json
import sys

from ..core.wire import TELEMETRY_FIELDS


def _plot(title: str, paths: list[tuple[str, str]]) -> dict:
    return {"title": title, "paths": [{"value": value, "enabled": True, "timestampMethod": "receiveTime",
                                       "label": label} for value, label in paths],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240}


def layout(name: str, ids: list[int]) -> dict:
    """The layout of a run of scenario ``name`` with agents ``ids``: three plots and the log."""
    ns = "/" + name
    y, lam = TELEMETRY_FIELDS.index("y"), TELEMETRY_FIELDS.index("lambda")
    outputs = []
    for k, i in enumerate(sorted(ids)):
        outputs += [(f"{ns}/agent_{i}/telemetry.data[{y}]", f"y_{i}"), (f"{ns}/y_star.data[{k}]", f"y*_{i}")]
    config = {
        "Plot!outputs": _plot("y_i against y*_i", outputs),
        "Plot!lambda": _plot("lambda_i", [(f"{ns}/agent_{i}/telemetry.data[{lam}]", f"lambda_{i}")
                                          for i in sorted(ids)]),
        "Plot!error": _plot("max |y - y*|", [(f"{ns}/max_error.data", "max error")]),
        "RosOut!log": {"searchTerms": [], "minLogLevel": 1, "topicToRender": "/rosout"},
    }
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": {"direction": "column", "splitPercentage": 62,
                       "first": {"direction": "row", "first": "Plot!outputs", "second": "Plot!lambda"},
                       "second": {"direction": "row", "first": "Plot!error", "second": "RosOut!log"}}}


def layout_text(name: str, ids: list[int]) -> str:
    """The layout as the file holds it (indented JSON, newline at the end)."""
    return json.dumps(layout(name, ids), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Print the layout of the scenario given on the command line."""
    from ..core.errors import PasscoordError
    from ..core.scenario import load_scenario
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print("usage: python -m passcoord_ros.network.foxglove_layout SCENARIO > layout.json", file=sys.stderr)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        scn = load_scenario(argv[0])
    except PasscoordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(layout_text(scn.name, list(scn.ids)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
