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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    group: dict[str, str] = {}
    for item in items:
        marker = next(item.iter_markers("xdist_group"), None)
        if marker is None:
            name = item.nodeid.split("::", 1)[0]
            item.add_marker(pytest.mark.xdist_group(name))
        else:
            name = str(marker.kwargs.get("name", marker.args[0] if marker.args else "default"))
        group[item.nodeid] = name
    slow = {group[item.nodeid] for item in items if next(item.iter_markers("slow"), None)}
    items.sort(key=lambda item: group[item.nodeid] not in slow)  # stable: slow groups first
