"""How the suite is shared among pytest-xdist workers (`-n auto` in pyproject.toml).

Each test module runs on one worker, so that its module and session fixtures (servers,
simulations, cached reconstructions) are built once; a module that marks its own
``xdist_group`` (the accuracy suite, by specimen and error class) is shared finer.
"""

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if next(item.iter_markers("xdist_group"), None) is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
