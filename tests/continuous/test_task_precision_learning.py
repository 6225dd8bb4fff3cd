"""precision-learning at reduced size: u-AIC learns the true encoder variance, the AIC does not."""

import pytest

from tasks import precision_learning


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("precision_learning")
    return precision_learning.run(precision_learning.Config(trials=2, duration=3.0, out=str(out))), out


def test_uaic_learns_a_variance_near_the_true_one(metrics):
    result, _ = metrics
    assert all(0.5 < ratio < 2.0 for ratio in result["uaic"]["ratio_to_true"])


def test_aic_learned_variance_is_far_from_the_true_one(metrics):
    result, _ = metrics
    assert all(ratio > 100 for ratio in result["aic"]["ratio_to_true"])


def test_learned_variance_figure_is_written(metrics):
    _, out = metrics
    assert (out / "learned_variance.png").exists()
