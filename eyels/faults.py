"""``python -m eyels.faults episodes=N seed=S out_dir=D [closed-loop overrides]``: the fault campaign
(:mod:`eyels.studies.faults`)."""

from __future__ import annotations

import sys

from eyels.studies.faults import main

if __name__ == "__main__":
    sys.exit(main())
