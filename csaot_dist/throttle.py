"""Logging a flood without drowning in it: act on the 1st, 10th, 100th, ... occurrence only."""


def first_of_each_decade(n: int) -> bool:
    """True for n = 1, 10, 100, ...: a flood of bad messages stays visible in the log but cheap."""
    return n >= 1 and n == 10 ** (len(str(n)) - 1)
