"""Figures of jaxsf.report.tables: what they evaluate and that they are written."""
import numpy as np

from jaxsf.report import figures


def test_fig4_evaluates_the_surface_in_two_vectorised_calls(tmp_path):
    """fig4 asks for the height on the whole grid and on the whole path, one
    call each (arrays in, same-shaped array out), never point by point."""
    calls = []

    def height(x, y):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        calls.append(x.shape)
        return 0.01 * np.sin(3 * x) * np.cos(2 * y)

    path_xy = np.stack([np.full(50, 0.7), np.linspace(-0.5, 0.5, 50), np.zeros(50)], axis=1)
    out = tmp_path / "fig4.png"
    figures.fig4(height, path_xy, str(out), title="t")
    assert calls == [(201, 121), (50,)]
    assert out.stat().st_size > 10_000
