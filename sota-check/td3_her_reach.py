"""Learning check: TD3-HER on Reach, default budget (10 epochs), several seeds.

    python sota-check/td3_her_reach.py [--seeds 0,1,2] [extra overrides ...]

Runs the recipe once per seed and appends one line per seed, plus a verdict, to
docs/sota-check/report.md. Passes when every seed's final clean success rate is >= 0.95
(paper: 100% after 10 epochs).
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import run_check  # noqa: E402

if __name__ == "__main__":
    run_check("td3_her", task="Reach", threshold=0.95)
