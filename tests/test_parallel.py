"""parallel_map: the training stages' fits on every core, each exactly as alone."""

import os
import subprocess
import sys

import pytest
import torch

from dmlram.core.errors import ContractError
from dmlram.core.parallel import parallel_map


def test_results_come_in_order_from_other_processes_and_closures_work():
    offset = 10  # a closure: the workers inherit it by fork

    def job(i):
        return i + offset, os.getpid(), torch.get_num_threads()

    out = parallel_map(job, list(range(6)), workers=2)
    assert [v for v, _, _ in out] == list(range(10, 16))
    assert os.getpid() not in {pid for _, pid, _ in out} and all(t == 1 for _, _, t in out)
    assert [v for v, _, _ in parallel_map(job, [0, 1], workers=1)] == [10, 11]  # in this process
    assert {pid for _, pid, _ in parallel_map(job, [0], workers=4)} == {os.getpid()}


FIT_HERE_AND_THERE = """
import numpy as np, torch
from dmlram.core.parallel import parallel_map

def fit(seed):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 2))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    x, y = torch.randn(64, 8), torch.randn(64, 2)
    for _ in range(20):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()
    return net(x).detach().numpy()

torch.set_num_threads(1)
there = parallel_map(fit, [0, 1, 2], workers=2)  # first: a child cannot run autograd once its parent has
here = [fit(s) for s in (0, 1, 2)]
assert all(np.array_equal(a, b) for a, b in zip(here, there))
assert not np.array_equal(here[0], here[1])
print("same bits")
"""


def test_a_fit_gives_the_same_bits_in_a_worker_as_here():
    """In a fresh interpreter: torch refuses autograd in a process forked after its parent ran a
    backward pass (the stages fork before any fit; this test process may have trained already)."""
    proc = subprocess.run([sys.executable, "-c", FIT_HERE_AND_THERE], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "same bits" in proc.stdout, proc.stderr[-2000:]


def test_spawned_workers_give_what_forked_ones_do():
    """Where fork is unsafe (macOS) the workers are spawned and the job sent by cloudpickle."""
    offset = 10

    def job(i):
        return i * i + offset, os.getpid(), torch.get_num_threads()

    forked = parallel_map(job, list(range(4)), workers=2, start_method="fork")
    spawned = parallel_map(job, list(range(4)), workers=2, start_method="spawn")
    assert [v for v, _, _ in spawned] == [v for v, _, _ in forked] == [10, 11, 14, 19]
    assert os.getpid() not in {pid for _, pid, _ in spawned} and all(t == 1 for _, _, t in spawned)


def test_an_error_in_a_worker_is_raised_here():
    def job(i):
        if i == 2:
            raise ContractError(f"item {i} is bad")
        return i

    for method in ("fork", "spawn"):
        with pytest.raises(ContractError, match="item 2 is bad"):
            parallel_map(job, [0, 1, 2, 3], workers=2, start_method=method)
