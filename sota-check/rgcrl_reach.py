"""Learning check: RGCRL on Reach, default budget (10 epochs), several seeds.

    python sota-check/rgcrl_reach.py [--seeds 0,1,2] [extra overrides ...]

Passes when every seed's final clean success rate and success rate under the mixed attack
are >= 0.95 (paper, Table II: 1.000 / robustness 0.003). Appends to docs/sota-check/report.md.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import run_check  # noqa: E402

if __name__ == "__main__":
    run_check("rgcrl", task="Reach", threshold=0.95,
              extra={"eval_attacked/success_rate": (0.95, "min")})
