"""``csaot bench fanin``, from a checkout: the code is csaot_dist/bench/fanin.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.fanin import main

if __name__ == "__main__":
    sys.exit(main())
