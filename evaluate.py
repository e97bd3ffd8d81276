"""Evaluate BallBeam-v0 agents on scenarios and keep leaderboards (the same as ``ballbeam-evaluate``).

    python evaluate.py                                   # the default leaderboard
    python evaluate.py --agents pid_lqr --scenarios sine
    python evaluate.py leaderboard | plot | list

The command line lives in :mod:`ballbeam_eval.cli`; see docs/evaluation.md.
"""

import sys

from ballbeam_eval.cli import main

if __name__ == "__main__":
    sys.exit(main())
