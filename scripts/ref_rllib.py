"""The RLlib reference trainer standalone, from a checkout: the code is csaot_dist/bench/references/rllib.py."""

import sys

from csaot_dist.bench.references.rllib import main

if __name__ == "__main__":
    sys.exit(main())
