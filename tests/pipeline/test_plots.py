"""The Fig. 4-style plot is a deterministic PNG drawn from arrays."""

import numpy as np

from pipeline.plots import learning_curves_png


def _curves(shift=0.0):
    rng = np.random.default_rng(0)
    return {"q": rng.normal(size=(4, 20)) + shift, "clear": rng.normal(size=(4, 20)) + 1}


def test_png_is_deterministic_without_software_metadata():
    first = learning_curves_png(_curves(), "Distractor (0, 0)")
    assert first.startswith(b"\x89PNG\r\n\x1a\n")
    assert first == learning_curves_png(_curves(), "Distractor (0, 0)")
    assert b"Software" not in first and b"matplotlib" not in first.lower()


def test_png_depends_on_the_data():
    assert learning_curves_png(_curves(), "t") != learning_curves_png(_curves(shift=5.0), "t")


def test_png_of_a_single_run():
    assert learning_curves_png({"q": np.arange(10.0)[None, :]}, "one run").startswith(b"\x89PNG")
