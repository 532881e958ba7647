"""``csaot bench agents``, from a checkout: the code is csaot_dist/bench/agents.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.agents import main

if __name__ == "__main__":
    sys.exit(main())
