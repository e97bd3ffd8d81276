"""Train a learned agent for BallBeam-v0 (the same as ``ballbeam-train``).

    python train.py --algo ppo --config configs/ppo.yaml --seed 0 --out runs/ppo-0

The command line lives in :mod:`ballbeam_train.cli`.
"""

import sys

from ballbeam_train.cli import main

if __name__ == "__main__":
    sys.exit(main())
