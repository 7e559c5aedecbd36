"""What the hot paths do not import: the vector-level model no renderer (scipy.special), a rendered frame
not scipy.stats (its Poisson tables are computed by scipy.stats' own formula, bit for bit), the evaluate
report not numba."""

import numpy as np
import pytest
from _helpers import modules_after


def test_the_vector_level_model_imports_no_renderer():
    mods = modules_after("import startrack.render.vectors")
    assert "startrack.render.renderer" not in mods and "scipy.special" not in mods


def test_rendering_a_frame_imports_no_scipy_stats():
    code = (
        "from startrack.scene import load_scene\nfrom startrack.render import Renderer\n"
        "Renderer(load_scene('demo').with_frames(count=1, seed=1)).render_index(0)"
    )
    assert "scipy.stats" not in modules_after(code)


def test_the_evaluate_report_names_numba_without_importing_it():
    code = "from startrack.app.evaluate.report import machine_description\nassert machine_description()['numba']"
    assert "numba" not in modules_after(code)


def test_the_render_package_exports_on_first_use():
    import startrack.render as render
    from startrack.render import Renderer, render_frame

    assert Renderer.__module__ == "startrack.render.renderer" and callable(render_frame)
    with pytest.raises(AttributeError, match="no attribute"):
        render.__getattr__("not_a_name")


def test_poisson_tables_equal_scipy_stats():
    from scipy.special import pdtrc
    from scipy.stats import poisson

    from startrack.render.sensor import _poisson_pmf

    for lam in (0.0, 1e-9, 0.3, 3.7, 100.5, 1234.56, 19999.9, 65000.0, 1e6):
        c = np.arange(max(0, int(lam - 12 * lam**0.5 - 12)), int(lam + 12 * lam**0.5 + 13))
        np.testing.assert_array_equal(_poisson_pmf(c, lam), poisson.pmf(c, lam))
        assert pdtrc(float(c[-1]), lam) == poisson.sf(c[-1], lam)
