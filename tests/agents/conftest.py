import pytest
import torch

from metricrl.agents import Batch


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def state_batch(B=16, n=56, A=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(B, n, generator=g), torch.rand(B, A, generator=g) * 2 - 1,
                 torch.rand(B, generator=g) * 2, torch.randn(B, n, generator=g))


def pixel_batch(B=8, A=6, seed=0, hw=84):
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randint(0, 256, (B, 9, hw, hw), generator=g, dtype=torch.uint8),
                 torch.rand(B, A, generator=g) * 2 - 1, torch.rand(B, generator=g) * 4,
                 torch.randint(0, 256, (B, 9, hw, hw), generator=g, dtype=torch.uint8))
