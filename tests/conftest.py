import os

import pytest
import torch

# Two cores on CI: one thread per test process keeps timings predictable.
torch.set_num_threads(int(os.environ.get("NFWM_TEST_THREADS", "1")))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)
