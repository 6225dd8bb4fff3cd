"""Action modes: the most likely plan, sampled plans, the action marginal and its precision."""

import torch

from aiflow.discrete import action_marginals, enumerate_plans, select_action


def _plans_and_posterior():
    plans = enumerate_plans([2, 3], 1)  # (6, 1, 2)
    q = torch.tensor([[0.30, 0.0, 0.0, 0.25, 0.25, 0.20]])
    return plans, q


def test_marginal_mode_picks_each_factors_most_probable_control():
    plans, q = _plans_and_posterior()
    marginals = action_marginals(q, torch.nn.functional.one_hot(plans[:, 0, :]).float())
    torch.testing.assert_close(marginals[0, 0, :2], torch.tensor([0.30, 0.70]))
    torch.testing.assert_close(marginals[0, 1], torch.tensor([0.55, 0.25, 0.20]))
    assert select_action(q, plans, "marginal").tolist() == [[1, 0]]
    assert select_action(q, plans, "max_plan").tolist() == [[0, 0]]  # the single most likely plan differs


def test_high_action_precision_makes_sampling_deterministic():
    plans, q = _plans_and_posterior()
    generator = torch.Generator().manual_seed(0)
    draws = torch.cat(
        [select_action(q, plans, "sample_marginal", generator, action_precision=200.0) for _ in range(50)]
    )
    assert (draws == torch.tensor([1, 0])).all()
    draws = torch.cat([select_action(q, plans, "sample", generator, action_precision=200.0) for _ in range(50)])
    assert (draws == torch.tensor([0, 0])).all()


def test_unit_action_precision_samples_the_marginal():
    plans, q = _plans_and_posterior()
    generator = torch.Generator().manual_seed(1)
    draws = torch.cat([select_action(q.expand(4000, -1), plans, "sample_marginal", generator)])
    frequency = (draws[:, 0] == 1).float().mean()
    assert abs(float(frequency) - 0.70) < 0.03
    assert abs(float((draws[:, 1] == 0).float().mean()) - 0.55) < 0.03
