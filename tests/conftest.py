"""pytest's hooks for this suite."""


def pytest_collection_modifyitems(items):
    """The real-Slurm grid first: most of its minute is Slurm's requeue delay, which the other worker's tests then fill
    (last, the other worker would have nothing left to run beside it)."""
    items.sort(key=lambda item: not item.name.startswith("test_grid_on_real_slurm"))
