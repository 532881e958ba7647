"""``csaot bench scaling``, from a checkout: the code is csaot_dist/bench/scaling.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.scaling import main

if __name__ == "__main__":
    sys.exit(main())
