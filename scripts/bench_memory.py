"""``csaot bench memory``, from a checkout: the code is csaot_dist/bench/memory.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.memory import main

if __name__ == "__main__":
    sys.exit(main())
