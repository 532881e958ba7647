"""``csaot bench learner``, from a checkout: the code is csaot_dist/bench/learner.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.learner import main

if __name__ == "__main__":
    sys.exit(main())
