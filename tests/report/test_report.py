"""Summary table and the written report (shapecube.report)."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from shapecube.analysis import headline as analysis
from shapecube.report import markdown as report
from shapecube.testing import synthetic_cube

NOISE = {"lsst": 0.35, "euclid": 0.25, "catcomb": 0.15, "jointpix": 0.12}


def test_summary_table_rows():
    ds = synthetic_cube(16_000, seed=4, noise=NOISE)
    ds2, cal, acc, ne = analysis.products(ds)
    df = report.summary_table(ds2, cal=cal, cal_acc=acc, ne=ne)
    assert list(df.columns) == ["quantity", "ours", "paper", "note"]
    q = dict(zip(df.quantity, df.ours))
    # shrinkage with constant noise per method is the noise ratio (delta_e estimates it)
    np.testing.assert_allclose(q["mean shrinkage delta_e^lsst / delta_e^jointpix"], 0.35 / 0.12, rtol=0.1)
    np.testing.assert_allclose(q["mean shrinkage delta_e^catcomb / delta_e^jointpix"], 0.15 / 0.12, rtol=0.1)
    assert "2.32" in set(df.paper)
    assert any(s.startswith("N_eff gain jointpix vs lsst at m ~ 24.5") for s in df.quantity)
    assert any(s.startswith("largest |m|, euclid") for s in df.quantity)
    # N_eff gains follow from the noise levels: compute by hand for the 24.5-25.2 window
    sel = (ds2.mag >= 24.5) & (ds2.mag <= 25.2)
    t = 0.28**2 / (ds2.delta_e**2 + 0.28**2)
    s2n = ds2.s2n
    n_by = (t.where(sel & (s2n > 10), 0)).sum("galaxy").compute()
    gain = float(n_by.sel({"method": "jointpix"}) / n_by.sel({"method": "lsst"}) - 1)
    np.testing.assert_allclose(q["N_eff gain jointpix vs lsst, 24.5-25.2"], gain, rtol=1e-10)


def test_write_report(tmp_path):
    ds = synthetic_cube(12_000, seed=5, noise=NOISE, chunk=3000)
    path = report.write_report(ds, tmp_path / "rep")
    assert path.name == "report.md" and path.exists()
    text = path.read_text()
    assert "| quantity | ours | paper | note |" in text
    assert "mean shrinkage delta_e^lsst / delta_e^jointpix" in text
    # 12,000 galaxies: the grid policy's 12 x 5 (>= 200 per cell), said in the text and the attrs
    assert "precision grid 12 x 5" in text and '"grid": "coarse"' in text and '"grid_shape": "12 x 5"' in text
    assert '"seed": 5' in text
    for n in range(1, 7):
        png = tmp_path / "rep" / f"fig{n}.png"
        assert png.exists() and png.stat().st_size > 1000
        assert f"fig{n}.png" in text


def test_summary_shrinkage_follows_injected_noise():
    """The shrinkage rows compare methods (a regression guard: a selection that silently ignored
    the method would give exactly 1)."""
    from shapecube.report.markdown import summary_table
    from shapecube.testing import synthetic_cube

    noise = {"lsst": 0.2, "euclid": 0.1, "catcomb": 0.06, "jointpix": 0.05}
    table = summary_table(synthetic_cube(40000, seed=2, noise=noise)).set_index("quantity")
    for d in ("lsst", "euclid", "catcomb"):
        ours = float(table.loc[f"mean shrinkage delta_e^{d} / delta_e^jointpix", "ours"])
        assert ours == pytest.approx(noise[d] / noise["jointpix"], rel=0.1)
