"""matplotlib for the figures (reports, evaluations, previews), always headless: the daemon's PC and CI
have no display, and a figure must never need one."""


def headless_pyplot():
    """matplotlib.pyplot on the Agg backend (imported on first use: matplotlib is slow to import)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt
