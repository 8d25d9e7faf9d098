"""Fig. 3-style PNG (clean test success per epoch) of runs outside a sweep, e.g. the partial
Push runs:

    python sota-check/curves_plot.py docs/curves/push.png Push \
        td3_her=docs/curves/td3_her_Push_s0.json rgcrl=docs/curves/rgcrl_Push_s0.json

Each ``method=file`` is a run's ``progress.json`` (or a copy); one seed per method.
"""
import json
import sys
from pathlib import Path

from rgcrl_trl.sweep import curve_rows, plot_curves

if __name__ == "__main__":
    out, task, *runs = sys.argv[1:]
    groups = {}
    for item in runs:
        method, path = item.split("=", 1)
        curve = json.loads(Path(path).read_text())["curve"]
        groups[(task, method)] = {"curves": {0: [(r["epoch"], r["eval/success_rate"])
                                                 for r in curve]}}
    plot_curves(curve_rows(groups), Path(out))
    print(out)
