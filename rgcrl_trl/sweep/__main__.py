"""``python -m rgcrl_trl.sweep ...``: the sweep's command line (:mod:`.cli`)."""
import sys

from .cli import main

sys.exit(main())
