"""Benchmarks (`make bench`). Each prints figures and a ratio against a reference measured in the same run."""


def fixed_work(additions: int) -> int:
    """Pure-Python work that never changes (the machine references): its time is the machine's speed."""
    total = 0
    for i in range(additions):
        total += i
    return total
