"""``csaot bench env``, from a checkout: the code is csaot_dist/bench/env.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.env import main

if __name__ == "__main__":
    sys.exit(main())
