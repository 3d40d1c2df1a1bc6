"""The self-contained HTML report: escaping, embedded PNGs, atomic writing."""

from __future__ import annotations

import base64
import re
from html.parser import HTMLParser

import pytest

from sensing.pipeline.report import Report, figure_png
from sysid.errors import OutputExistsError, ParameterError


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)

    def handle_data(self, data):
        self.text.append(data)


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 1.5))
    FigureCanvasAgg(fig)
    fig.subplots().plot([0, 1], [1, 0])
    return fig


def test_text_is_escaped_and_figures_embedded(tmp_path):
    rep = Report("fit <arm & co>", "intro with <script>alert(1)</script>")
    sec = rep.section("Parameters", "k < 1 & d > 0")
    sec.table(["name", "value"], [["<b>k</b>", 0.56], ["d", "1e-3"]], caption="what the numbers mean")
    png = figure_png(_figure())
    sec.figure(png, "a line")
    sec.status("stage x: not available", "missing")
    html = rep.to_html()
    parser = _Collect()
    parser.feed(html)
    assert "script" not in parser.tags and "b" not in parser.tags  # user text never becomes markup
    assert "fit <arm & co>" in "".join(parser.text)
    (data,) = re.findall(r'src="data:image/png;base64,([^"]+)"', html)
    assert base64.b64decode(data) == png
    assert re.search(r'<td class="num">0.56</td>', html)  # numbers right-aligned
    path = rep.write(tmp_path / "r.html")
    assert path.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    with pytest.raises(OutputExistsError, match="--force"):
        rep.write(tmp_path / "r.html")
    rep.write(tmp_path / "r.html", force=True)


def test_bad_blocks_are_rejected():
    sec = Report("x").section("s")
    with pytest.raises(ParameterError, match="row has 1 cells"):
        sec.table(["a", "b"], [["only one"]])
    with pytest.raises(ParameterError, match="not a PNG"):
        sec.figure(b"GIF89a", "wrong format")
    with pytest.raises(ParameterError, match="status kind"):
        sec.status("x", "bad")
