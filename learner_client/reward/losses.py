"""The reward models' losses, as in the paper: MSE for ratings and descriptions, Bradley-Terry
cross-entropy for the pairwise types, with "equal" answers as ties (target probability 0.5)."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812


def set_values(rewards: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The value of each weighted set of pairs: ``sum_p weights * rewards`` over the last axis.

    A segment's value is its predicted return (weights 1; 1/T for a rating's mean reward); a
    description's is the mean predicted reward of the pairs it describes. Padding has weight 0.
    """
    return (rewards * weights).sum(dim=-1)


def regression_loss(values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean squared error between predicted values and targets (ratings on [-1, 1], rewards)."""
    return F.mse_loss(values, targets)


def preference_loss(first: torch.Tensor, second: torch.Tensor, p_first: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry cross-entropy: ``P(first better) = sigmoid(value_first - value_second)``
    against the answer's probability (1 first, 0 second, 0.5 equal)."""
    return F.binary_cross_entropy_with_logits(first - second, p_first)
