"""The previews the service serves are the matplotlib plots, where the storage layout puts them."""

from __future__ import annotations

from PIL import Image
from test_plots import make_result

from worker.plots import PLOT_NAMES, expected_size_px
from worker.previews import PREVIEW_NAMES, write_previews
from worker.store.layout import PREVIEW_NAMES as SERVED
from worker.store.layout import PREVIEW_SUFFIXES, Layout


def test_preview_names_are_the_served_names():
    assert PREVIEW_NAMES is SERVED is PLOT_NAMES
    assert SERVED == ("phase", "amplitude", "probe", "positions", "error")


def test_write_previews_writes_every_file_the_layout_names(tmp_path):
    layout = Layout(tmp_path)
    paths = write_previews(make_result(), layout.previews_dir("job-1"))
    assert sorted(paths) == sorted(PREVIEW_NAMES)
    written = sorted(layout.previews_dir("job-1").iterdir())
    assert written == sorted(
        layout.preview_file("job-1", n, s) for n in PREVIEW_NAMES for s in PREVIEW_SUFFIXES
    )
    for name, path in paths.items():
        assert path == layout.preview_file("job-1", name)
        with Image.open(path) as png:
            png.verify()
        with Image.open(path) as png:
            assert png.size == expected_size_px(name)
