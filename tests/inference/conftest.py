"""Fixtures of the inference tests."""

import pytest
import torch

from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel


@pytest.fixture(scope="module")
def model():
    """An untrained ``tiny`` two-stage model, seeded: the pipeline's plumbing, not its accuracy."""
    torch.manual_seed(0)
    return TwoStageModel(ModelConfig.from_preset("tiny")).eval()
