"""``csaot bench teacher``, from a checkout: the code is csaot_dist/bench/teacher.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.teacher import main

if __name__ == "__main__":
    sys.exit(main())
