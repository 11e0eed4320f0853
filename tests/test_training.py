"""The training loop's optimizer: torch's AdamW update, bit for bit, without importing torch._dynamo."""

import subprocess
import sys

import torch
from torch import nn

from dmlram.models.training import AdamW


def test_adamw_matches_torch_bit_for_bit():
    torch.manual_seed(0)
    ours = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Linear(16, 3))
    theirs = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Linear(16, 3))
    theirs.load_state_dict(ours.state_dict())
    initial = {k: v.clone() for k, v in ours.state_dict().items()}
    opt_ours = AdamW(ours.parameters(), lr=3e-3, weight_decay=1e-4)
    opt_theirs = torch.optim.AdamW(theirs.parameters(), lr=3e-3, weight_decay=1e-4)
    x, y = torch.randn(64, 6), torch.randn(64, 3)
    for _ in range(30):
        for model, opt in ((ours, opt_ours), (theirs, opt_theirs)):
            opt.zero_grad()
            nn.functional.mse_loss(model(x), y).backward()
            opt.step()
    moved = False
    for a, b, start in zip(ours.state_dict().values(), theirs.state_dict().values(), initial.values()):
        assert torch.equal(a, b)
        moved = moved or not torch.equal(a, start)  # the optimizer changed the weights it was given
    assert moved


def test_a_fit_does_not_import_torch_dynamo():
    """torch's optimizers import torch._dynamo on first use (seconds per training process)."""
    code = """
import sys
import numpy as np
import torch
from torch import nn
from types import SimpleNamespace
from dmlram.models.training import fit
x = np.random.default_rng(0).normal(size=(40, 4)).astype(np.float32)
take = lambda rows: {"x": x[rows], "target": x[rows, :2]}
hp = SimpleNamespace(lr=1e-2, weight_decay=0.0, epochs=3, patience=2, batch_size=16)
fit(nn.Linear(4, 2), lambda m, b: m(torch.from_numpy(b["x"])), take, np.arange(30), np.arange(30, 40), hp=hp, seed=0)
assert "torch._dynamo" not in sys.modules, "torch._dynamo was imported"
"""
    subprocess.run([sys.executable, "-c", code], check=True)
