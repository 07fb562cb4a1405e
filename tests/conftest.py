"""How the suite is shared among pytest-xdist workers (`-n auto` in pyproject.toml).

Each test module runs on one worker, so that its module and session fixtures (servers,
simulations, cached reconstructions) are built once; a module that marks its own
``xdist_group`` (the accuracy suite, by specimen and error class) is shared finer.

Groups with a ``slow`` test are handed out first (with ``--no-loadscope-reorder`` in
pyproject.toml a free worker gets the next group in collection order; xdist's default order,
the groups with most tests first, left the long single-test groups for the end): the long
ones then overlap each other and the short ones fill in at the end, instead of one long group
running alone while the other workers idle.
"""

import pytest


def _group(item: pytest.Item) -> str:
    marker = next(item.iter_markers("xdist_group"), None)
    if marker is None:
        return item.nodeid.split("::", 1)[0]
    return str(marker.kwargs.get("name", marker.args[0] if marker.args else "default"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if next(item.iter_markers("xdist_group"), None) is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    slow_groups = {_group(item) for item in items if next(item.iter_markers("slow"), None)}
    items.sort(key=lambda item: _group(item) not in slow_groups)  # stable: slow groups first
