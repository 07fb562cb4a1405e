"""The previews the service serves are the matplotlib plots, under the service's names."""

from __future__ import annotations

from PIL import Image
from test_plots import make_result

from service.layout import PREVIEW_NAMES as SERVED
from worker.plots import expected_size_px
from worker.previews import PREVIEW_NAMES, write_previews


def test_preview_names_are_the_served_names():
    assert PREVIEW_NAMES == SERVED == ("phase", "amplitude", "probe", "positions", "error")


def test_write_previews_writes_png_svg_and_thumbnails(tmp_path):
    paths = write_previews(make_result(), tmp_path / "previews")
    assert sorted(paths) == sorted(PREVIEW_NAMES)
    names = sorted(p.name for p in (tmp_path / "previews").iterdir())
    assert names == sorted(f"{n}{s}" for n in PREVIEW_NAMES for s in (".png", ".svg",
                                                                       ".thumb.png"))
    for name, path in paths.items():
        assert path == tmp_path / "previews" / f"{name}.png"
        with Image.open(path) as png:
            png.verify()
        with Image.open(path) as png:
            assert png.size == expected_size_px(name)
