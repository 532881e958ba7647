"""The CleanRL-style reference trainer standalone, from a checkout: the code is csaot_dist/bench/references/cleanrl.py."""

import sys

from csaot_dist.bench.references.cleanrl import main

if __name__ == "__main__":
    sys.exit(main())
