"""``csaot bench recovery``, from a checkout: the code is csaot_dist/bench/recovery.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.recovery import main

if __name__ == "__main__":
    sys.exit(main())
